"""Candidates linked into proposals: the same object on neighbouring keyframes of one recording (the feature
motion carries one box onto the other), a group confirmed by how often or how surely it is seen."""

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


def group(conf: dict, found: list[Candidate], maps: ChangeMaps, frames: dict[str, FrameSet],
          features: dict[str, FeatureSet], motion_conf: dict) -> list[Proposal]:
    """Candidates linked across neighbouring keyframes into proposals (confirmed or rejected), ids assigned."""
    parent = list(range(len(found)))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for kind, rec in {(c.kind, c.recording) for c in found}:
        members = [i for i, c in enumerate(found) if c.kind == kind and c.recording == rec]
        keyframes = sorted({found[i].frame for i in members})
        fs, motion = frames[rec], Motion(motion_conf, features[rec])
        for k, a in enumerate(keyframes):
            for b in keyframes[k + 1:k + 1 + conf["link_gap"]]:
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
        elif len(seen) < needed(conf, maps, best.kind) and score < conf["confirm_score"]:
            p.decide(Status.UNCONFIRMED, f"rejected: seen on {len(seen)} keyframe(s), best mean probability "
                                         f"{score:.2f} < {conf['confirm_score']}")
        proposals.append(p)
    proposals.sort(key=lambda p: (not p.confirmed, p.kind, p.frames[0], p.best.box))
    for n, p in enumerate(p for p in proposals if p.confirmed):
        if n < conf["max_objects"]:
            p.id = conf["first_id"] + n
        else:
            p.decide(Status.TOO_MANY, f"rejected: more than {conf['max_objects']} proposals")
    return proposals
