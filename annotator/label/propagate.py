"""Prompts → object tracks: one prompt on one frame is enough.

From each prompted frame the object is carried to the neighbouring frame by the motion of the
local features inside its box (a RANSAC similarity between the two frames' matched keypoints;
the whole frame's motion where the box holds too few), and the segmenter is prompted again there
with the moved box. A prompt on a later frame replaces the propagated mask from that frame on.
Propagation stops where the object leaves the view, the features lose it, the segmenter's
predicted IoU collapses, or the mask jumps in size. A track must not grow into its surroundings a
little on every frame (no single step large): each mask is also held against its anchor, the
prompted frame's mask — its area times the features' scale change since then, and its appearance —
and a mask that fills its box whole is suspect (a real object rarely does: the segmenter gave the
box); such a runaway mask is replaced by the segmenter's answer to the anchor's box carried by the
features, and where that one runs away too the track stops, saying so. An object that stopped (it
left the view, was occluded, the features lost it) is looked for again for a while where the
features carry the place it was lost, and taken up again where the mask there passes the checks.
Every recording is swept once forward and once backward, all its objects together, so each frame is
embedded at most twice. By default the segmenter runs on every second frame only (``segment_every``): on the
frames between, where the features on the mask move together, the segmenter's last mask is moved on by their
motion and refined on the frame's edges: as good a frame's distance away, without the embedding (labels.json
counts those frames as carried).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from annotator.boxes import box_of
from annotator.ingest import FrameSet
from annotator.io.cache import files_key
from annotator.label.prompts import FramePrompt, ObjectPrompt, Prompts
from annotator.label.tracks import MaskSource, ObjectTrack
from annotator.matching import match
from annotator.matching.features import FeatureSet
from annotator.segment import prompt_region
from annotator.segment.onnx_models import Prompt
from annotator.segment.predictor import Predictor
from annotator.segment.prompt_region import grow
from annotator.threads import background

confs = {"default": {"min_iou": 0.3, "min_matches": 8, "ransac_px": 3.0, "box_margin": 0.1, "min_visible": 0.5,
                     "max_area_change": 4.0, "min_box_px": 4, "max_appearance_change": 0.65,
                     "match": match.confs["mnn-ratio"], "kept_embeddings": 64, "restrict_masks": True,
                     "refine_masks": True, "max_growth": 2.0, "max_box_fill": 0.97, "box_fill_margin": 0.02,
                     "max_anchor_appearance_change": 0.8, "max_lost_frames": 30, "pick_up_every": 2,
                     "mask_motion": True, "mask_margin": 3, "segment_every": 2,
                     "carry_agreement": 0.5}}
# kept_embeddings: frames the forward sweep embeds and the backward sweep will need again are kept (4 MB each)
# max_appearance_change: Bhattacharyya distance of the hue-saturation histograms of the object's mask in two
# neighbouring frames; above it the moved box holds something else (a wide pan, a lost track)
# restrict_masks: cut each mask to what its prompt allows (annotator.segment.prompt_region); False keeps the raw masks
# refine_masks: move each (restricted) mask's boundary to the image's edges (annotator.segment.refine)
# max_growth: a mask's area over its anchor's (the prompted frame's mask) times the features' area change since
# max_box_fill: a mask covering this share of its bounding box (and box_fill_margin more than its anchor did) is
# suspect: the box, not the object
# max_anchor_appearance_change: as max_appearance_change, against the anchor's mask (a slow drift onto another thing)
# mask_motion: a track moves with the features on its own mask (grown by mask_margin px), not all inside its box
# max_lost_frames, pick_up_every: a track that stopped is looked for again (every so many frames, so long) where
# the features carry the place it was lost; taken up where a mask there passes the checks and looks like the anchor
# segment_every: the segmenter runs on every n-th frame of a sweep (and on every prompted one); a track crosses the
# frames between with the segmenter's last mask moved by the features on it, refined on that frame's edges (no
# embedding, no decoding); the segmenter runs there after all where the moved mask leaves nothing in the frame, or
# where fewer than carry_agreement of the features on the mask agree with the motion (it changed shape)


@dataclass
class Anchor:
    """What a track is held against between prompts: the prompted frame's mask area and appearance, the
    prompted box carried by the features, and the features' scale change since (area ratio)."""

    area: float
    fill: float  # the share of its bounding box the mask covers
    histogram: np.ndarray
    box: tuple
    area_scale: float = 1.0

    def carry(self, M: np.ndarray) -> None:
        """Moves the prompted box on by the features' 2×3 similarity ``M`` and adds its area change."""
        self.box, self.area_scale = moved_box(self.box, M), self.area_scale * abs(np.linalg.det(M[:, :2]))


@dataclass
class Lost:
    """Where a track that stopped was lost: its box, carried by the features since, and its last masked frame."""

    box: tuple
    last: int
    frames: int = 0  # frames looked through since
    looked: int = 0  # ``frames`` when it was last looked for


def box_fill(mask: np.ndarray) -> float:
    """The share of its bounding box a (non-empty) mask covers."""
    x0, y0, x1, y1 = box_of(mask)
    return float(mask.sum()) / max((x1 - x0) * (y1 - y0), 1.0)


class Motion:
    """Feature matches between two working frames of one recording (computed once per pair)."""

    def __init__(self, conf: dict, features: FeatureSet):
        self.conf, self.features, self.cache = conf, features, {}

    def __call__(self, a: int, b: int) -> tuple[np.ndarray, np.ndarray]:
        if (a, b) not in self.cache:
            m = match.match_descriptors(self.conf["match"], self.features.descriptors(a), self.features.descriptors(b))
            self.cache[(a, b)] = (self.features.keypoints(a)[m[:, 0]], self.features.keypoints(b)[m[:, 1]])
        return self.cache[(a, b)]

    def similarity(self, box, a: int, b: int, size: tuple[int, int], mask: np.ndarray | None = None
                   ) -> np.ndarray | None:
        """The 2×3 similarity carrying ``box`` of frame a into frame b, or None where too few matches agree: from
        the features on the object's ``mask`` (where given, grown by ``mask_margin`` px), else those inside its box,
        else the frame's."""
        return self.fit(box, a, b, size, mask)[0]

    def fit(self, box, a: int, b: int, size: tuple[int, int], mask: np.ndarray | None = None
            ) -> tuple[np.ndarray | None, float]:
        """``similarity``, and the share of the features on ``mask`` that agree with it (0 where there were too few
        and it came from the box's or the frame's): how rigidly the object moved."""
        src, dst = self(a, b)
        x0, y0, x1, y1 = grow(box, self.conf["box_margin"], size)
        inside = (src[:, 0] >= x0) & (src[:, 0] < x1) & (src[:, 1] >= y0) & (src[:, 1] < y1)
        choices = [inside, np.ones(len(src), bool)]
        if mask is not None:
            k = 2 * self.conf["mask_margin"] + 1
            grown = cv2.dilate(mask.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
            px = np.clip(np.round(src).astype(int), 0, [mask.shape[1] - 1, mask.shape[0] - 1])
            choices.insert(0, grown[px[:, 1], px[:, 0]])
        for i, sel in enumerate(choices):  # the object's own features, else the frame's
            if sel.sum() >= self.conf["min_matches"]:
                M, inl = cv2.estimateAffinePartial2D(src[sel], dst[sel], method=cv2.RANSAC,
                                                     ransacReprojThreshold=self.conf["ransac_px"])
                if M is not None and inl.sum() >= self.conf["min_matches"]:
                    return M, float(inl.sum() / sel.sum()) if mask is not None and i == 0 else 0.0
        return None, 0.0

    def move_box(self, box, a: int, b: int, size: tuple[int, int]) -> tuple[tuple | None, str]:
        """``box`` of frame a carried into frame b, or None with the reason."""
        M = self.similarity(box, a, b, size)
        return (None, "the features lost it") if M is None else (moved_box(box, M), "")


def moved_box(box, M: np.ndarray) -> tuple:
    """The bounding box of ``box``'s corners moved by the 2×3 transform ``M``."""
    corners = np.array([[box[0], box[1]], [box[2], box[1]], [box[0], box[3]], [box[2], box[3]]])
    moved = corners @ M[:, :2].T + M[:, 2]
    return (*moved.min(0), *moved.max(0))


def _visible(box, size, conf) -> tuple[tuple | None, str]:
    w, h = size
    x0, y0, x1, y1 = box
    area = max(x1 - x0, 0) * max(y1 - y0, 0)
    cx0, cy0, cx1, cy1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    seen = max(cx1 - cx0, 0) * max(cy1 - cy0, 0)
    if area <= 0 or seen / area < conf["min_visible"] or min(cx1 - cx0, cy1 - cy0) < conf["min_box_px"]:
        return None, "it left the view"
    return (cx0, cy0, cx1, cy1), ""


def appearance(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The hue-saturation histogram of the masked pixels (normalised), to tell the object from others."""
    hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV)
    hist = cv2.calcHist([hsv], [0, 1], mask.astype(np.uint8), [16, 16], [0, 180, 0, 256])
    return cv2.normalize(hist, hist, 1, 0, cv2.NORM_L1)


def _refined(image: np.ndarray, mask: np.ndarray, prompt: FramePrompt) -> np.ndarray:
    p = Prompt.of(prompt.box, prompt.points, prompt.labels)
    return prompt_region.refined(mask, image, p.box, p.points, p.labels)


def propagate(conf: dict, predictor: Predictor, frames: FrameSet, features: FeatureSet,
              objects: list[ObjectPrompt], progress: bool = True) -> list[ObjectTrack]:
    """Tracks of ``objects`` (all prompted in the recording ``frames``). ``predictor`` gives unrefined masks:
    the track is carried by the box of the segmenter's own mask, and with ``refine_masks`` the mask it keeps
    is refined (``prompt_region.refined``) — a track carried by refined boxes shrinks, each refined box a
    little tighter than the object's last."""
    prompts = {o.id: {frames.working_frame(p.frame): p.scaled(*frames.scale) for p in o.prompts} for o in objects}
    tracks = {o.id: ObjectTrack(o.id, o.kind, o.recording, source="prompt", prompt_frames=sorted(prompts[o.id]),
                                label=o.label) for o in objects}
    motion = Motion(conf, features)
    embedded = {"frame": None, "forward": True}
    revisited = max(min(p) for p in prompts.values()) if prompts else 0  # the backward sweep works below it
    kept: dict[int, object] = {}
    images: dict[int, np.ndarray] = {}

    def image(f: int) -> np.ndarray:
        if f not in images:
            if len(images) > 4:
                images.pop(next(iter(images)))
            images[f] = np.ascontiguousarray(frames.image(f))
        return images[f]

    def embed(f: int):
        if embedded["frame"] == f:
            return
        if f in kept:
            predictor.set_embedding(kept.pop(f))
        else:
            predictor.set_image(image(f))
            again = embedded["forward"] and f < revisited  # the backward sweep comes back to this frame
            if again and len(kept) < conf["kept_embeddings"]:
                kept[f] = predictor.embedding
        embedded["frame"] = f

    worker, refining = background(), {}  # (object, frame) -> the future of its refined mask
    raw: dict[tuple[int, int], np.ndarray] = {}  # (object, frame) -> the segmenter's mask, until the next step

    def finish(track: ObjectTrack, f: int, mask: np.ndarray, prompt: FramePrompt) -> None:
        """Keeps ``mask`` as the track's on ``f``: refined on the worker thread (OpenCV's GrabCut releases the
        GIL) while the sweep goes on to the next frame's embedding; ``refined_mask`` waits for it."""
        track.masks[f] = mask  # (its place in the track's order; replaced by the refined mask)
        raw[(track.id, f)] = mask  # the segmenter's own mask: the next step's features are those on it
        if conf["refine_masks"] and conf["restrict_masks"]:  # raw masks are raw, as in the predictor
            refining[(track.id, f)] = worker.submit(_refined, image(f), mask, prompt)

    def refined_mask(track: ObjectTrack, f: int) -> np.ndarray:
        """The track's (refined) mask on ``f``."""
        if (track.id, f) in refining:
            track.masks[f] = refining.pop((track.id, f)).result()
        return track.masks[f]

    held: dict[int, Anchor] = {}  # object -> its anchor in this sweep

    def anchor_of(track: ObjectTrack, f: int, mask: np.ndarray, box) -> Anchor:
        return Anchor(float(mask.sum()), box_fill(mask), appearance(image(f), mask), box)

    def checked(track: ObjectTrack, f: int, prev: int, box, mask: np.ndarray, score: float) -> tuple[str, bool]:
        """Why the mask ``box`` prompted on ``f`` cannot carry the track on ('' where it can), and whether it is a
        runaway (grown into its surroundings, or the box)."""
        before = refined_mask(track, prev).sum()
        if score < conf["min_iou"]:
            return "the predicted IoU collapsed", False
        if not mask.any():
            return "the mask vanished", False
        if not 1 / conf["max_area_change"] <= mask.sum() / max(before, 1) <= conf["max_area_change"]:
            return "the mask jumped in size", False
        here = appearance(image(f), mask)
        if cv2.compareHist(appearance(image(prev), refined_mask(track, prev)), here, cv2.HISTCMP_BHATTACHARYYA) \
                > conf["max_appearance_change"]:
            return "its appearance changed (another object?)", False
        anchor = held[track.id]
        if cv2.compareHist(anchor.histogram, here, cv2.HISTCMP_BHATTACHARYYA) > conf["max_anchor_appearance_change"]:
            return "it no longer looks like the prompted object", False
        growth = mask.sum() / max(anchor.area * anchor.area_scale, 1.0)
        fill = box_fill(mask)
        if growth > conf["max_growth"]:
            return f"it grew into its surroundings ({growth:.1f}x the prompted area)", True
        if fill > max(conf["max_box_fill"], anchor.fill + conf["box_fill_margin"]):
            return f"the mask fills its box ({100 * fill:.0f} %: the box, not the object)", True
        return "", False

    lost: dict[int, Lost] = {}  # object -> where it was lost (a track that stopped, carried by the features)

    def segmented(f: int) -> bool:
        """Whether the segmenter runs on ``f`` (else live tracks cross it with their masks moved by the features)."""
        return f % conf["segment_every"] == 0

    def step(track: ObjectTrack, box, prev: int, f: int) -> tuple | None:
        """The track carried from ``prev`` into ``f``: its new box, or None (the reason recorded, the object
        marked lost)."""
        own = raw.get((track.id, prev)) if prev in prompts[track.id] else raw.pop((track.id, prev), None)
        M, agreement = motion.fit(box, prev, f, frames.size, own if conf["mask_motion"] else None)
        moved = box if M is None else moved_box(box, M)
        visible, why = (None, "the features lost it") if M is None else _visible(moved, frames.size, conf)
        if visible is None:
            track.stops.append(f"frame {frames.source_indices[f]}: {why}")
            lost[track.id] = Lost(moved, prev)
            return None
        anchor = held[track.id]
        anchor.carry(M)
        if not segmented(f) and own is not None and agreement >= conf["carry_agreement"]:
            carried = cv2.warpAffine(own.astype(np.uint8), M, frames.size, flags=cv2.INTER_NEAREST) > 0
            if carried.any():
                finish(track, f, carried, FramePrompt(f, box_of(carried)))
                track.scores[f] = track.scores[prev]
                track.carried.add(f)
                return box_of(carried)
        embed(f)
        prompt = FramePrompt(f, visible)
        mask, score = predictor.best_mask(prompt.box, prompt.points, prompt.labels)
        why, runaway = checked(track, f, prev, visible, mask, score)
        if runaway:  # the anchor's box, carried, instead
            carried, _ = _visible(anchor.box, frames.size, conf)
            if carried is not None:
                retry = FramePrompt(f, carried)
                retry_mask, retry_score = predictor.best_mask(retry.box, retry.points, retry.labels)
                if not checked(track, f, prev, carried, retry_mask, retry_score)[0]:
                    prompt, mask, score, why = retry, retry_mask, retry_score, ""
        if why:
            track.stops.append(f"frame {frames.source_indices[f]}: {why} (predicted IoU {score:.2f})")
            lost[track.id] = Lost(moved, prev)
            return None
        finish(track, f, mask, prompt)
        track.scores[f] = score
        return box_of(mask)

    def pick_up(track: ObjectTrack, prev: int, f: int) -> tuple | None:
        """A lost object looked for again on ``f`` where the features carry the place it was lost: taken up
        where the segmenter's mask there passes every check and looks like the prompted object; None while not."""
        where, anchor = lost[track.id], held[track.id]
        M = motion.similarity(where.box, prev, f, frames.size)
        if M is not None:
            where.box = moved_box(where.box, M)
            anchor.carry(M)
        where.frames += 1
        if where.frames > conf["max_lost_frames"]:
            del lost[track.id]
            return None
        box, _ = _visible(where.box, frames.size, conf)
        if box is None or where.frames - where.looked < conf["pick_up_every"] or not segmented(f):
            return None
        where.looked = where.frames
        embed(f)
        prompt = FramePrompt(f, box)
        mask, score = predictor.best_mask(prompt.box, prompt.points, prompt.labels)
        if checked(track, f, where.last, box, mask, score)[0]:
            return None
        if cv2.compareHist(anchor.histogram, appearance(image(f), mask), cv2.HISTCMP_BHATTACHARYYA) \
                > conf["max_appearance_change"]:
            return None
        del lost[track.id]
        finish(track, f, mask, prompt)
        track.scores[f] = score
        track.stops.append(f"frame {frames.source_indices[f]}: picked up again")
        return box_of(mask)

    def carry(track: ObjectTrack, state: dict, prev: int, f: int) -> None:
        """One object from ``prev`` into ``f`` in a sweep: a live track stepped on, a lost one looked for."""
        if track.id in state:
            state[track.id] = step(track, state[track.id], prev, f)
        elif track.id in lost:
            state[track.id] = pick_up(track, prev, f)
        if state.get(track.id, 0) is None:
            del state[track.id]

    n = len(frames)
    bar = tqdm(total=2 * n, desc=f"propagate {frames.name}", unit="frame", disable=not progress, leave=False)
    state: dict[int, tuple] = {}  # object -> its box in the previous frame of the sweep
    anchors: dict[tuple[int, int], Anchor] = {}  # (object, prompt frame) -> what its prompt gave
    for f in range(n):  # forward from each object's first prompt, re-anchored at every prompt
        for oid, track in tracks.items():
            if f in prompts[oid]:
                embed(f)
                given = prompts[oid][f]
                mask, track.scores[f] = predictor.best_mask(given.box, given.points, given.labels)
                finish(track, f, mask, given)
                state[oid] = box_of(mask)
                lost.pop(oid, None)
                if state[oid] is None:
                    track.stops.append(f"frame {frames.source_indices[f]}: the prompt gave an empty mask")
                    del state[oid]
                else:
                    anchors[(oid, f)] = anchor_of(track, f, mask, state[oid])
                    held[oid] = replace(anchors[(oid, f)])
            elif f > 0:
                carry(track, state, f - 1, f)
        bar.update()
    state, embedded["forward"] = {}, False
    lost.clear()
    for f in range(n - 1, -1, -1):  # backward from each object's first prompt
        for oid, track in tracks.items():
            first = min(prompts[oid])
            if f == first and (oid, f) in anchors:
                held[oid] = replace(anchors[(oid, f)])
                state[oid] = held[oid].box
            elif f < first:
                carry(track, state, f + 1, f)
        bar.update()
    bar.close()
    for oid, f in list(refining):
        refined_mask(tracks[oid], f)
    return list(tracks.values())


class PromptSource(MaskSource):
    """Tracks from a person's prompts, propagated by the segmenter; each object is cached under
    ``cache/<id>.npz`` with a key of its prompts, the segmenter, the frames and the settings, so
    a rerun with an edited prompts file recomputes only the objects it touches."""

    name = "prompt"

    def __init__(self, conf: dict, prompts: Prompts, segmenter: str, features: dict[str, FeatureSet], cache: Path,
                 progress: bool = True):
        self.conf, self.prompts, self.segmenter = conf, prompts, segmenter
        self.features, self.cache, self.progress = features, Path(cache), progress
        self.recomputed: list[int] = []

    def _segmenter_key(self) -> list:
        from annotator.segment.onnx_models import BUNDLED_DIR

        root = BUNDLED_DIR if self.segmenter == "bundled" else Path(self.segmenter)
        return files_key(root.glob("*.onnx") if root.is_dir() else [root])

    def tracks(self, frames: dict[str, FrameSet]) -> list[ObjectTrack]:
        objects = [o for o in self.prompts.objects if o.id not in self.prompts.remove]
        seg_key = self._segmenter_key()
        keys = {o.id: json.dumps([o.key(), seg_key, frames[o.recording].root.name, self.features[o.recording].key,
                                  self.conf], sort_keys=True, default=str) for o in objects}  # features: their frames
        done, todo = {}, []
        for o in objects:
            base = ObjectTrack(o.id, o.kind, o.recording, source=self.name, label=o.label)
            cached = ObjectTrack.load(self.cache / f"{o.id}.npz", keys[o.id], base)
            if cached is None:
                todo.append(o)
            else:
                done[o.id] = cached
        if todo:
            predictor = Predictor(self.segmenter, restrict=self.conf["restrict_masks"], refine=False)
            for rec in sorted({o.recording for o in todo}):
                group = [o for o in todo if o.recording == rec]
                for track in propagate(self.conf, predictor, frames[rec], self.features[rec], group, self.progress):
                    track.save(self.cache / f"{track.id}.npz", keys[track.id])
                    done[track.id] = track
        self.recomputed = [o.id for o in todo]
        return [done[o.id] for o in objects]
