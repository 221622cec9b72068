"""Stage: warp-and-segment labels, the paper's M_app ∪ M_dis for every query frame.

Appeared objects come from their query tracks. A disappeared object is taken from up to
``sources`` matched frames of the recording it was segmented in (the query frame's verified
neighbourhood), each mask warped into the query frame (``auto``: by parallax, homography, COLMAP
plane or visual hull; ``homography``: 2-D only; ``colmap``: 3-D only), and the label keeps the
pixels most warps agree on (a strict majority: both of two, two of three), so one bad warp does
not make a bad label; whole masks are taken before ones cut by their frame's border, and where the
sources' ``auto`` warps disagree, the mode whose warps agree best (:func:`agreeing_warps`). Every
frame and object records its sources, warp modes, a confidence and flags: no reliable match, warp
rejected, sources disagree, cut by the border, low predicted IoU, not marked by VSCDNet (a proposed
object's mask there, or in a warp's source frame, is mostly unchanged to VSCDNet: propagation may
have left the object).

Writes ``<out>/labels/`` (the layout ``annotate score`` reads; frames at the query's own
resolution) and returns the per-frame records the review logs.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from annotator.ingest import FrameSet
from annotator.io.atomic import atomic_dir
from annotator.io.labels import LabelWriter
from annotator.label import coco
from annotator.label.tracks import ObjectTrack
from annotator.metrics import iou
from annotator.threads import thread_map
from annotator.reconstruction.model import Model3D
from annotator.warps import WARPS, auto, colmap
from annotator.warps.auto import ObjectWarp

confs = {"default": {"warp": "auto", "sources": 3, "min_pixels": 30, "agree_iou": 0.5, "low_iou": 0.7,
                     "weak_matches": True, "switch_gain": 0.1, "colmap": colmap.confs["default"]}}
# weak_matches: a query frame whose match is flagged (too few verified inliers for the whole frame) still
# gets the object's warps, each with its own reliability checks, and the flag "weak match"; switch_gain (set
# before measuring): how much better another mode's warps must agree to replace auto's disagreeing ones; colmap: the
# 3-D warps' settings (warps.colmap); warp: auto | homography | colmap (the pipeline makes a reconstruction unless
# homography)
COLMAP_MODES = ("colmap-hull", "colmap-plane")
PER_SOURCE_MODES = ("homography-local", "homography-global", "colmap-plane")  # the hull is one for all sources
UNMARKED = "not marked by VSCDNet"
SINGLE_VIEW = "single view"  # a proposal seen once, where no other view shows its place: a person confirms it


@dataclass
class Inputs:
    """What the stage reads: the matching chain's result (frames, features, matches, verifiers),
    the reconstruction (or None), the object tracks, and the query frames marked no-change."""

    matched: object
    model: Model3D | None
    tracks: list[ObjectTrack]
    no_change_frames: set[int] = field(default_factory=set)  # source query frame numbers
    source: str = ""
    extra: dict = field(default_factory=dict)  # more top-level keys for labels.json


def touches_border(mask: np.ndarray) -> bool:
    return bool(mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())


def pick_sources(conf: dict, neighbourhood: list[int], masks: dict[int, np.ndarray]) -> list[int]:
    """Up to ``sources`` frames of a query frame's matched neighbourhood (best first) that hold the object
    (≥ ``min_pixels``), whole masks first: a mask cut by its frame's border is a part of the object, and so is
    its warp, where another view shows all of it."""
    held = [j for j in neighbourhood if j in masks and masks[j].sum() >= conf["min_pixels"]]
    return sorted(held, key=lambda j: touches_border(masks[j]))[:conf["sources"]]


def consensus(masks: list[np.ndarray]) -> tuple[np.ndarray, float]:
    """Pixels a strict majority of ``masks`` hold, and their mean pairwise IoU (1 for one mask)."""
    votes = np.sum(masks, axis=0)
    agreed = votes * 2 > len(masks)
    pairs = [iou(a, b) for k, a in enumerate(masks) for b in masks[k + 1:]]
    return agreed, float(np.mean(pairs)) if pairs else 1.0


def _pick(warps: dict[str, ObjectWarp], mode: str) -> ObjectWarp:
    if mode != "colmap":
        return warps["auto"]
    for name in COLMAP_MODES:
        w = warps.get(name)
        if w is not None and w.reliable and w.mask is not None:
            return w
    return ObjectWarp("colmap", None, False, "no reliable 3-D warp")


class _Disappeared:
    """Warps one disappeared object's masks from its recording into query frames."""

    def __init__(self, conf: dict, inputs: Inputs, track: ObjectTrack):
        self.conf, self.inputs, self.track = conf, inputs, track
        m = inputs.matched
        self.features, self.query_features = m.features[track.recording], m.features["query"]
        self.size = m.frames["query"].size
        self.model = inputs.model if conf["warp"] != "homography" else None
        self._hull, self._hull_lock = None, threading.Lock()

    def hull(self) -> tuple:
        """The object's visual hull (``colmap.carve_hull``), carved on first use from its masks in the registered
        frames: the same for every query frame."""
        with self._hull_lock:  # union labels frames on threads: carve once
            if self._hull is None:
                track, model = self.track, self.model
                views = [(track.recording, j, self.features.keypoints(j), mask)
                         for j, mask in sorted(track.masks.items())
                         if model.registered(track.recording, j) and mask.sum() >= self.conf["min_pixels"]]
                self._hull = colmap.carve_hull(self.conf["colmap"], model, views)
            return self._hull

    def into(self, q: int, frame_match) -> tuple[np.ndarray | None, dict]:
        conf, track = self.conf, self.track
        sources = pick_sources(conf, frame_match.neighbourhood, track.masks)
        if not sources:
            return None, {}
        every = []
        for j in sources:
            verified = self.inputs.matched.verifiers[track.recording](q, j)
            every.append(auto.object_warps(conf["colmap"], self.features.keypoints(j),
                                           self.query_features.keypoints(q), verified.matches[:, ::-1], j,
                                           track.masks[j], q, self.size, self.model, track.recording,
                                           self.hull() if self.model is not None else (None, "")))
        chosen = agreeing_warps(conf, [_pick(w, conf["warp"]) for w in every], every)
        warped, rows = [], []
        for j, w in zip(sources, chosen):
            rows.append({"frame": int(self.inputs.matched.frames[track.recording].source_indices[j]),
                         "mode": w.reason.split(":")[0] if w.mode == "auto" else w.mode, "reliable": w.reliable,
                         "reason": w.reason, "predicted_iou": round(track.scores.get(j, 1.0), 3),
                         "mask": "carried by the features" if j in track.carried else "segmented"})
            if w.mask is not None:
                warped.append(w.mask)
        flags = []
        if not warped:
            return None, {"sources": rows, "flags": ["warp rejected"], "confidence": 0.0}
        mask, agreement = consensus(warped)
        if len(warped) > 1 and agreement < conf["agree_iou"]:
            flags.append("sources disagree")
        score = min(track.scores.get(j, 1.0) for j in sources)
        if score < conf["low_iou"]:
            flags.append("low predicted IoU")
        if any(j in track.unmarked for j in sources):
            flags.append(UNMARKED)
        if track.single_view:
            flags.append(SINGLE_VIEW)
        confidence = frame_match.confidence * (agreement if len(warped) > 1 else 0.5) * score
        # the warps as COCO-RLE: the records of a whole recording hold them until the review logs them, and as bool
        # arrays they were most of annotate pair's late peak memory
        return mask, {"sources": rows, "agreement": round(agreement, 3), "confidence": round(confidence, 3),
                      "flags": flags, "warped": [coco.encode(w) for w in warped]}


def _usable(w: ObjectWarp | None) -> bool:
    return w is not None and w.reliable and w.mask is not None


def agreeing_warps(conf: dict, chosen: list[ObjectWarp], every: list[dict[str, ObjectWarp]]) -> list[ObjectWarp]:
    """``auto``'s warps, unless its sources disagree (mean IoU < ``agree_iou``): then the per-source mode
    whose warps from the sources agree best, where it agrees better by ``switch_gain``. A right warp from
    several frames lands on one place; a wrong one (a plane fitted across a box's faces) lands on several.
    (The visual hull is drawn from all the object's views at once, the same for every source: its agreement
    says nothing.)"""
    masks = [w.mask for w in chosen if w.mask is not None]
    if conf["warp"] != "auto" or len(masks) < 2:
        return chosen
    agreement = consensus(masks)[1]
    if agreement >= conf["agree_iou"]:
        return chosen
    best, best_agreement = None, agreement + conf["switch_gain"]
    for mode in PER_SOURCE_MODES:
        options = [w[mode].mask for w in every if _usable(w.get(mode))]
        value = consensus(options)[1] if len(options) >= len(masks) else 0.0
        if value >= best_agreement:
            best, best_agreement = mode, value
    if best is None:
        return chosen
    return [ObjectWarp("auto", o.mask, True, f"{best}: its warps agree best ({best_agreement:.2f} against "
                                             f"{agreement:.2f}); {o.reason}") if _usable(o)
            else ObjectWarp("auto", None, False, f"{best}: not reliable here") for o in (w.get(best) for w in every)]


def main(conf: dict, inputs: Inputs, out: Path, force: bool = False) -> tuple[Path, list[dict]]:
    """Write ``out/labels`` and return one record per query frame, for the review: its objects (``instances``) and
    the disappeared objects' warps, as COCO-RLE (a whole recording's frames are held until the review logs them)."""
    if conf["warp"] not in WARPS:
        raise ValueError(f"warp must be one of {WARPS}")
    m = inputs.matched
    query: FrameSet = m.frames["query"]
    disappeared = {t.id: _Disappeared(conf, inputs, t) for t in inputs.tracks if t.kind == "disappeared"}
    objects = {t.id: t.record() for t in inputs.tracks}

    def label(q: int) -> dict:
        """Query frame q's record: its label (ids at the source size), flags and per-object details."""
        frame = int(query.source_indices[q])
        ids = np.zeros(query.size[::-1], np.uint8)
        rec = {"frame": frame, "objects": {}, "flags": []}
        if frame in inputs.no_change_frames:
            rec["flags"].append("marked no change")
        # in the tracks' order: where two overlap the first keeps the pixels (a person's objects come first)
        for t in ([] if frame in inputs.no_change_frames else inputs.tracks):
            if t.kind == "appeared":
                if q not in t.masks:
                    continue
                flags = (["low predicted IoU"] if t.scores[q] < conf["low_iou"] else []) + \
                    (["cut by the border"] if touches_border(t.masks[q]) else []) + \
                    ([UNMARKED] if q in t.unmarked else []) + ([SINGLE_VIEW] if t.single_view else [])
                ids[t.masks[q] & (ids == 0)] = t.id
                mode = "carried in the query by the features" if q in t.carried else "segmented in the query"
                rec["objects"][t.id] = {"kind": "appeared", "confidence": round(t.scores[q], 3), "flags": flags,
                                        "sources": [{"frame": frame, "mode": mode,
                                                     "predicted_iou": round(t.scores[q], 3)}]}
                continue
            oid, warp = t.id, disappeared[t.id]
            target = warp.track.recording
            if target not in m.matches:
                continue
            frame_match = m.matches[target][q]
            if frame_match.flagged and not conf["weak_matches"]:
                if any(j in warp.track.masks for j in frame_match.neighbourhood):
                    rec["objects"][oid] = {"kind": "disappeared", "confidence": 0.0, "sources": [],
                                           "flags": ["no reliable match"]}
                continue
            mask, detail = warp.into(q, frame_match)
            if not detail:
                continue
            if frame_match.flagged:
                detail["flags"].insert(0, "weak match")
            if mask is not None:
                ids[mask & (ids == 0)] = oid
                if touches_border(mask):
                    detail["flags"].append("cut by the border")
            rec["objects"][oid] = {"kind": "disappeared", **detail}
        for o in rec["objects"].values():
            rec["flags"] += [f for f in o["flags"] if f not in rec["flags"]]
        if ids.shape[::-1] != tuple(query.source_size):
            ids = cv2.resize(ids, tuple(query.source_size), interpolation=cv2.INTER_NEAREST)
        rec["ids"], rec["instances"] = ids, coco.instances(ids)  # the ids only until written: a frame's 300 KB
        return rec

    records = []
    with atomic_dir(Path(out) / "labels", "pair", force) as tmp:
        writer = LabelWriter(tmp, query.source_size, objects, inputs.source, inputs.extra)
        for rec in thread_map(label, range(len(query))):  # frames on threads, written in order
            details = {"flags": rec["flags"], "details": {str(k): {kk: vv for kk, vv in v.items() if kk != "warped"}
                                                          for k, v in rec["objects"].items()}}
            writer.add(rec["frame"], rec.pop("ids"), details=details)
            records.append(rec)
        writer.close()
        coco.write(tmp / "coco.json", [(r["frame"], r["instances"]) for r in records], query.source_size,
                   {t.id: t.kind for t in inputs.tracks})
    return Path(out) / "labels", records
