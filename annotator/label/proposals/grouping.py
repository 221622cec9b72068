"""Candidates linked into proposals: the same object on two keyframes of one recording that see the same place
(neighbours, or the ``link_views`` most alike by retrieval: a photo sweep shows a place on photos far apart) where
the feature motion carries one box onto the other; a group confirmed by how often or how surely it is seen. A
confident group seen once on a recording of a few views (fewer than ``keyframes``: photographs), where no other
view shows its place, is a **single view**: kept, for a person to confirm."""

from __future__ import annotations

import numpy as np

from annotator.boxes import box_iou, clipped
from annotator.ingest import FrameSet
from annotator.label.propagate import Motion
from annotator.label.proposals.change_maps import ChangeMaps
from annotator.label.proposals.records import Candidate, Proposal, Status
from annotator.matching.features import FeatureSet


def needed(conf: dict, maps: ChangeMaps, kind: str) -> int:
    """Keyframes a proposal of ``kind`` must be seen on: ``confirm_frames`` of ``keyframes``, scaled down for a
    recording with fewer keyframes (a handful of photographs, like ObChange's 4–6 views of a room, cannot show
    an object on 3), never below 2."""
    share = min(1.0, len(maps.frames.get(kind, [])) / conf["keyframes"])
    return max(2, min(conf["confirm_frames"], round(conf["confirm_frames"] * share)))


def confirm_score(conf: dict, maps: ChangeMaps) -> float:
    """The mean probability that confirms an object seen once: the model's own calibrated bar where its
    model.json has one (``annotate train calibrate``), else ``confirm_score``."""
    return conf["confirm_score"] if maps.sighting_score is None else maps.sighting_score


def alike(conf: dict, fs: FrameSet, descriptors: np.ndarray | None, keyframes: list[int]) -> dict[int, set[int]]:
    """Per source keyframe, the ``link_views`` other ``keyframes`` most alike to it by retrieval (``descriptors``:
    the recording's global descriptors per working frame; None: no retrieval, no such views)."""
    if descriptors is None or not conf["link_views"] or len(keyframes) < 2:
        return {a: set() for a in keyframes}
    g = np.asarray(descriptors)[[fs.working_frame(f) for f in keyframes]]
    sim = g @ g.T
    np.fill_diagonal(sim, -np.inf)
    return {a: {keyframes[j] for j in np.argsort(-sim[i], kind="stable")[:conf["link_views"]]}
            for i, a in enumerate(keyframes)}


def views(conf: dict, fs: FrameSet, descriptors: np.ndarray | None, keyframes: list[int]) -> dict[int, set[int]]:
    """Per source keyframe, the others that may show the same place: its ``link_gap`` neighbours either way and
    those most alike by retrieval (:func:`alike`)."""
    near = alike(conf, fs, descriptors, keyframes)
    for k, a in enumerate(keyframes):
        near[a] |= set(keyframes[max(0, k - conf["link_gap"]):k] + keyframes[k + 1:k + 1 + conf["link_gap"]])
    return near


def shown_elsewhere(c: Candidate, others: set[int], fs: FrameSet, motion: Motion, min_visible: float) -> bool:
    """Whether the feature motion carries ``c``'s box into one of the ``others`` keyframes, at least
    ``min_visible`` of it inside that frame: another view shows its place."""
    box = fs.to_working(c.box)
    for b in sorted(others):
        moved, _ = motion.move_box(box, fs.working_frame(c.frame), fs.working_frame(b), fs.size)
        if moved is None:
            continue
        inside = clipped(moved, fs.size)
        area = max((moved[2] - moved[0]) * (moved[3] - moved[1]), 1e-6)
        if (inside[2] > inside[0] and inside[3] > inside[1]
                and (inside[2] - inside[0]) * (inside[3] - inside[1]) >= min_visible * area):
            return True
    return False


def group(conf: dict, found: list[Candidate], maps: ChangeMaps, frames: dict[str, FrameSet],
          features: dict[str, FeatureSet], motion_conf: dict,
          descriptors: dict[str, np.ndarray] | None = None) -> list[Proposal]:
    """Candidates linked into proposals (confirmed or rejected), ids assigned; ``descriptors``: the recordings'
    global descriptors per working frame (the retrieval's), for the views alike."""
    descriptors = descriptors or {}
    motions = {rec: Motion(motion_conf, features[rec]) for rec in {c.recording for c in found}}
    parent = list(range(len(found)))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for kind, rec in {(c.kind, c.recording) for c in found}:
        members = [i for i, c in enumerate(found) if c.kind == kind and c.recording == rec]
        keyframes = sorted({found[i].frame for i in members})
        fs, motion = frames[rec], motions[rec]
        similar = alike(conf, fs, descriptors.get(rec), keyframes)
        for k, a in enumerate(keyframes):
            alike_later = {b for b in keyframes[k + 1:] if b in similar[a] or a in similar[b]}
            for b in dict.fromkeys(keyframes[k + 1:k + 1 + conf["link_gap"]] + sorted(alike_later)):
                wa, wb = fs.working_frame(a), fs.working_frame(b)
                for i in (i for i in members if found[i].frame == a):
                    moved, _ = motion.move_box(fs.to_working(found[i].box), wa, wb, fs.size)
                    if moved is None:
                        continue
                    moved = clipped(fs.to_source(moved), fs.source_size)  # regions end there
                    for j in (j for j in members if found[j].frame == b):
                        if box_iou(moved, found[j].box) >= conf["link_iou"]:
                            parent[root(j)] = root(i)
    groups: dict[int, list[Candidate]] = {}
    for i, c in enumerate(found):
        groups.setdefault(root(i), []).append(c)
    proposals = []
    for members in groups.values():
        best = max(members, key=lambda c: c.area)
        seen = sorted({c.frame for c in members})
        score = max(c.score for c in members)
        vetoes = [c.veto for c in members if c.veto is not None]
        veto = float(np.mean(vetoes)) if vetoes else 0.0
        sightings = [max((c for c in members if c.frame == f), key=lambda c: c.area) for f in seen]
        p = Proposal(best.kind, best.recording, seen, best, score, sightings=sightings)
        if veto >= conf["veto"]:
            p.decide(Status.DISAPPEARED_PLACE,
                     f"rejected: the place of a disappeared object (auxiliary → query {veto:.2f})")
        elif len(seen) < needed(conf, maps, best.kind) and score < confirm_score(conf, maps):
            p.decide(Status.UNCONFIRMED, f"rejected: seen on {len(seen)} keyframe(s), best mean probability "
                                         f"{score:.3f} < {confirm_score(conf, maps)}")
        elif len(seen) < needed(conf, maps, best.kind) and len(maps.frames.get(best.kind, [])) < conf["keyframes"]:
            # confident, seen too rarely on a recording of a few views: does another view show its place? (In a
            # video's keyframes every place is seen again, so one sighting there is no single view.)
            fs, run = frames[best.recording], maps.frames.get(best.kind, [])
            others = views(conf, fs, descriptors.get(best.recording), run)
            p.single_view = not any(shown_elsewhere(c, others.get(c.frame, set()) - set(seen), fs,
                                                    motions[best.recording], motion_conf["min_visible"])
                                    for c in sightings)
        proposals.append(p)
    proposals.sort(key=lambda p: (not p.confirmed, p.kind, p.frames[0], p.best.box))
    for n, p in enumerate(p for p in proposals if p.confirmed):
        if n < conf["max_objects"]:
            p.id = conf["first_id"] + n
        else:
            p.decide(Status.TOO_MANY, f"rejected: more than {conf['max_objects']} proposals")
    return proposals
