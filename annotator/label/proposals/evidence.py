"""VSCDNet's evidence inside a tracked proposal: per keyframe, how much of the track's mask it marks changed."""

from __future__ import annotations

import cv2
import numpy as np

from annotator.ingest import FrameSet
from annotator.label.proposals.change_maps import ChangeMaps
from annotator.label.proposals.records import Proposal
from annotator.label.tracks import ObjectTrack


def keyframe_evidence(track: ObjectTrack, maps: ChangeMaps, frames: FrameSet) -> dict[int, float]:
    """Per keyframe of its kind's run where the track has a mask (by working frame): the mean change
    probability inside that mask. Below one half, VSCDNet marks less than half of what the segmenter calls the
    object there: a wall a false alarm touched, an unchanged object a loose box took in, or a track that
    propagation carried onto another object."""
    values = {}
    for frame in maps.frames.get(track.kind, []):
        w = frames.working_frame_of(frame)
        mask = track.masks.get(w)
        if mask is None or not mask.any():
            continue
        prob = cv2.resize(maps.on(track.kind, frame), mask.shape[::-1], interpolation=cv2.INTER_LINEAR)
        values[w] = float(prob[mask].mean())
    return values


def evidence_bars(conf: dict, p: Proposal, frames: FrameSet, values: dict[int, float]) -> dict[int, float]:
    """Per evidence keyframe (working frame) the mean change probability VSCDNet must reach inside the track's
    mask: ``min_evidence``, or ``clicked_evidence`` on a keyframe the object was prompted on by a click
    (:func:`click_parts`): that click was chosen because VSCDNet marks only a part of the object there, so the
    whole object's mask holds, by design, more than VSCDNet marks."""
    clicked = {frames.working_frame(c.frame) for c in p.sightings if c.point}
    return {w: conf["clicked_evidence"] if w in clicked else conf["min_evidence"] for w in values}


def unmarked(track: ObjectTrack, marked: dict[int, bool]) -> set[int]:
    """The track's working frames whose nearest evidence keyframe VSCDNet does not mark (``marked``: per
    keyframe, its value at or above its bar, :func:`evidence_bars`): flagged for the reviewer (propagation may
    have carried the track onto something unchanged)."""
    if not marked:
        return set()
    keys = np.array(sorted(marked))
    return {f for f in track.masks if not marked[int(keys[np.abs(keys - f).argmin()])]}
