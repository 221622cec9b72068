"""The mask source of automatic discovery: the confirmed proposals (with a person's prompts) propagated into
tracks, checked once more against the evidence, and recorded with what became of every candidate."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from annotator.boxes import box_iou, box_of
from annotator.ingest import FrameSet
from annotator.label.prompts import ObjectPrompt, Prompts
from annotator.label.propagate import PromptSource
from annotator.label.proposals import change_maps
from annotator.label.proposals.change_maps import ChangeMaps
from annotator.label.proposals.evidence import evidence_bars, keyframe_evidence, unmarked
from annotator.label.proposals.grouping import group, needed
from annotator.label.proposals.parts import click_parts, separate
from annotator.label.proposals.records import UNTRACKED, Proposal, Status
from annotator.label.proposals.regions import candidates
from annotator.label.tracks import MaskSource, ObjectTrack
from annotator.matching.features import FeatureSet
from annotator.metrics import iou
from annotator.reconstruction.coverage import ViewCoverage


def _overlap(a: ObjectTrack, b: ObjectTrack) -> float:
    """Mean mask IoU of two tracks on the frames both hold (0 when none)."""
    common = sorted(set(a.masks) & set(b.masks))
    return float(np.mean([iou(a.masks[f], b.masks[f]) for f in common])) if common else 0.0


class ProposalSource(MaskSource):
    """The objects of a prompts file plus the confirmed proposals, each propagated by the segmenter.

    The prompts file wins: ``remove`` drops proposals by id; ``keep`` keeps one that a check after its
    tracking rejects; a prompted object with a proposal's id adds its prompts to that proposal (a
    correction); a proposal whose box lies on a person's object of the same recording (box IoU ≥
    ``link_iou`` on the proposal's frame) is dropped for it.

    ``coverage`` (the reference's views in the reconstruction, where there is one): an appeared object
    whose 3-D points no reference view shows is rejected — VSCDNet marks whatever stands where the
    reference never looked, and an unchanged object there cannot be told from an appeared one."""

    name = "prompt + proposal"

    def __init__(self, conf: dict, propagate_conf: dict, prompts: Prompts, segmenter: str,
                 recordings: dict[str, Path], features: dict[str, FeatureSet], work: Path, progress: bool = True,
                 coverage: ViewCoverage | None = None, descriptors: dict[str, np.ndarray] | None = None):
        self.conf, self.propagate_conf, self.prompts, self.segmenter = conf, propagate_conf, prompts, segmenter
        self.recordings, self.features, self.work, self.progress = recordings, features, Path(work), progress
        self.coverage, self.descriptors = coverage, descriptors  # the retrieval's global descriptors, per recording
        self.proposals: list[Proposal] = []
        self.recomputed: list[int] = []

    def _source(self, prompts: Prompts) -> PromptSource:
        return PromptSource(self.propagate_conf, prompts, self.segmenter, self.features, self.work / "objects",
                            self.progress)

    def _lying_on(self, p: Proposal, frames: dict[str, FrameSet], tracks: list[ObjectTrack]) -> int | None:
        """The id of the first of ``tracks`` whose mask's box on the proposal's frame overlaps its box."""
        fs = frames[p.recording]
        w = fs.working_frame(p.best.frame)
        for t in tracks:
            b = box_of(t.masks[w]) if t.recording == p.recording and w in t.masks else None
            if b is not None and box_iou(fs.to_source(b), p.best.box) >= self.conf["link_iou"]:
                return t.id
        return None

    def tracks(self, frames: dict[str, FrameSet]) -> list[ObjectTrack]:
        maps = change_maps.main(self.conf, self.recordings, self.work / "proposals", self.progress)
        found = separate(self.conf, candidates(self.conf, maps), frames, self.segmenter,
                         self.propagate_conf["restrict_masks"])
        self.proposals = group(self.conf, found, maps, frames, self.features, self.propagate_conf, self.descriptors)
        click_parts(self.conf, self.proposals, frames, self.segmenter, self.propagate_conf["restrict_masks"])
        proposed = {p.id: p for p in self.proposals if p.confirmed}
        corrections = {o.id: o for o in self.prompts.objects if o.id in proposed}
        people = self._source(Prompts([o for o in self.prompts.objects if o.id not in proposed], self.prompts.remove))
        tracks = people.tracks(frames)
        objects = []
        for pid, p in proposed.items():
            owner = self._lying_on(p, frames, tracks)  # a person's object
            if pid in self.prompts.remove:
                p.decide(Status.REMOVED, "removed by the prompts file")
            elif owner is not None:
                p.decide(Status.PERSONS_OBJECT, f"dropped: a person's object is there (id {owner})")
            else:
                prompt = p.prompt()
                if pid in corrections:
                    prompt = ObjectPrompt(pid, p.kind, p.recording, prompt.prompts + corrections[pid].prompts,
                                          prompt.label)
                    p.decide(Status.CORRECTED, "confirmed, corrected by the prompts file")
                objects.append(prompt)
        machine = self._source(Prompts(objects))
        proposed_tracks = self._merged(machine.tracks(frames), proposed, frames, maps)
        for t in proposed_tracks:
            t.source = "proposal (vscdnet)" + (", corrected by a prompt" if t.id in corrections else
                                               ", kept by the prompts file" if t.id in self.prompts.keep else "")
        self.recomputed = people.recomputed + machine.recomputed
        return tracks + proposed_tracks

    def _merged(self, tracks: list[ObjectTrack], proposed: dict[int, Proposal], frames: dict[str, FrameSet],
                maps: ChangeMaps) -> list[ObjectTrack]:
        """Tracks of one object proposed twice merged (mean mask IoU ≥ ``merge_iou`` on their common frames);
        rejected candidates lying on a track count as its sightings; objects seen on fewer than :func:`needed`
        keyframes in all, whose mask VSCDNet marks on fewer than half of their keyframes, or (appeared) whose
        place no reference view shows are rejected; a person's correction, or ``keep``, keeps an object."""
        kept: list[ObjectTrack] = []
        for t in sorted(tracks, key=lambda t: -len(t.masks)):
            same = next((k for k in kept if k.kind == t.kind and k.recording == t.recording
                         and _overlap(k, t) >= self.conf["merge_iou"]), None)
            if same is None:
                kept.append(t)
                continue
            for f, mask in t.masks.items():
                if f not in same.masks:
                    same.masks[f], same.scores[f] = mask, t.scores[f]
                    if f in t.carried:
                        same.carried.add(f)
            proposed[same.id].frames = sorted(set(proposed[same.id].frames) | set(proposed[t.id].frames))
            proposed[t.id].decide(Status.MERGED, f"merged into {same.id} (the same object)")
        for p in (p for p in self.proposals if p.status in UNTRACKED):
            owner = self._lying_on(p, frames, kept)  # a proposed object
            if owner is not None:
                proposed[owner].frames = sorted(set(proposed[owner].frames) | set(p.frames))
                p.decide(Status.SIGHTING, f"a sighting of {owner}")
        out = []
        for t in sorted(kept, key=lambda t: t.id):
            p = proposed[t.id]
            values = keyframe_evidence(t, maps, frames[t.recording])
            bars = evidence_bars(self.conf, p, frames[t.recording], values)
            marked = {w: v >= bars[w] for w, v in values.items()}
            p.evidence = float(np.mean(list(marked.values()))) if marked else None
            if p.status is Status.CORRECTED:
                out.append(t)
                continue
            rejection = self._rejection(t, p, maps, marked)
            if rejection is not None and t.id not in self.prompts.keep:
                p.decide(rejection[0], f"rejected: {rejection[1]}")
                continue
            if rejection is not None:
                p.decide(Status.KEPT, f"confirmed, kept by the prompts file (else rejected: {rejection[1]})")
            elif len(p.frames) < needed(self.conf, maps, t.kind):  # kept as a single view (_rejection)
                t.single_view = True
                p.decide(Status.SINGLE_VIEW, f"confirmed, single view: seen on {len(p.frames)} keyframe(s), no "
                                             "other view shows its place (confirm it, or remove it in the prompts "
                                             "file)")
            t.unmarked = unmarked(t, marked)
            out.append(t)
        return out

    def _rejection(self, track: ObjectTrack, p: Proposal, maps: ChangeMaps,
                   marked: dict[int, bool]) -> tuple[Status, str] | None:
        """Why a tracked proposal is not an object, and in words (None: it is one)."""
        if len(p.frames) < needed(self.conf, maps, track.kind) and not p.single_view:
            return Status.FEW_KEYFRAMES, f"seen on {len(p.frames)} keyframe(s) only (another view shows its place)"
        if p.evidence is not None and p.evidence < self.conf["min_marked_share"]:
            return Status.UNCHANGED, f"mostly unchanged (VSCDNet marks its mask on {sum(marked.values())} of " \
                                     f"{len(marked)} keyframes)"
        if track.kind == "appeared" and self._in_reference(track, p) is False:
            return Status.NOT_IN_REFERENCE, "not seen in the reference (no reference view shows its place; it " \
                                            "cannot be told from an unchanged object)"
        return None

    def _in_reference(self, track: ObjectTrack, p: Proposal) -> bool | None:
        """Whether a reference view shows the 3-D points the query observes inside the track's masks (on its
        frames registered in the reconstruction); None where it cannot be told. Kept on ``p``."""
        cov = self.coverage
        if cov is None or not cov.usable or track.recording not in cov.model.poses:
            return None
        keypoints = self.features[track.recording]
        ids = [cov.model.object_points(track.recording, w, keypoints.keypoints(w), mask)
               for w, mask in track.masks.items() if cov.model.registered(track.recording, w)]
        points = cov.model.points[np.unique(np.concatenate(ids))] if ids else np.zeros((0, 3))
        p.in_reference = cov.sees(points)
        return p.in_reference

    def counts(self) -> dict[str, int]:
        """Candidate groups per status (the summary's figures)."""
        statuses = [p.status.value for p in self.proposals]
        return {s: statuses.count(s) for s in sorted(set(statuses))}

    def record(self) -> dict:
        """What labels.json says of the discovery: the method and every candidate group with its status."""
        return {"method": "vscdnet", "model": str(self.conf["model"]),
                "candidates": [p.record() for p in self.proposals]}
