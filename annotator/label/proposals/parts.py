"""The segmenter on a candidate's region: split a region that holds several objects, and click on the whole
object where a region's box prompts only a part of it."""

from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np

from annotator.boxes import box_of
from annotator.ingest import FrameSet
from annotator.label.proposals.records import Candidate, Proposal
from annotator.label.proposals.regions import deepest
from annotator.metrics import iou

if TYPE_CHECKING:
    from annotator.segment.predictor import Predictor


class _KeyframePredictor:
    """One unrefined segmenter predictor for candidates visited keyframe by keyframe: each keyframe's image is
    embedded once, when the first candidate on it asks (the model loads on the first)."""

    def __init__(self, segmenter: str, restrict: bool):
        self.segmenter, self.restrict = segmenter, restrict
        self.predictor, self.embedded = None, None

    def on(self, fs: FrameSet, w: int) -> Predictor:
        from annotator.segment.predictor import Predictor

        if self.predictor is None:
            self.predictor = Predictor(self.segmenter, restrict=self.restrict, refine=False)
        if self.embedded != (fs.name, w):
            self.predictor.set_image(np.ascontiguousarray(fs.image(w)))
            self.embedded = (fs.name, w)
        return self.predictor


def separate(conf: dict, found: list[Candidate], frames: dict[str, FrameSet], segmenter: str,
             restrict: bool = True) -> list[Candidate]:
    """A region that holds several objects (VSCDNet marks two neighbouring changed objects as one blob) split
    into one candidate per object: the segmenter is clicked at the region's distance-transform peaks (at most
    ``split_seeds``, ``split_gap`` of the region's size apart), and each distinct mask that lies mostly inside
    the region (≥ ``split_inside`` of its pixels) becomes a candidate; a region with fewer than two stays.
    ``restrict``: the segmenter's masks cut to what the click allows, as in propagation; their boundaries are
    not refined (the split counts objects: on the validation pairs refined click masks split more regions,
    object recall 0.874 → 0.857, precision 0.751 → 0.725, measured before tracks were carried by the
    segmenter's own masks)."""
    from skimage.feature import peak_local_max

    keyframes, out = _KeyframePredictor(segmenter, restrict), []
    for c in found:
        fs = frames[c.recording]
        w = fs.working_frame_of(c.frame)
        if c.pixels is None or w is None:
            out.append(c)
            continue
        region = cv2.resize(c.pixels.astype(np.uint8), fs.size, interpolation=cv2.INTER_NEAREST)
        depth = cv2.distanceTransform(region, cv2.DIST_L2, 5)
        peaks = peak_local_max(depth, min_distance=max(2, int(conf["split_gap"] * np.sqrt(region.sum()))),
                               threshold_abs=conf["split_min_depth"], num_peaks=conf["split_seeds"],
                               exclude_border=False)
        if len(peaks) < 2:
            out.append(c)
            continue
        predictor = keyframes.on(fs, w)
        inside = cv2.dilate(region, np.ones((5, 5), np.uint8)).astype(bool)
        masks = []
        for y, x in peaks:
            mask, _ = predictor.best_mask(points=((float(x), float(y)),), labels=(1,))
            inside_share = (mask & inside).sum() / max(int(mask.sum()), 1)
            distinct = all(iou(mask, m) < conf["distinct_iou"] for m in masks)
            if mask.sum() >= conf["min_area"] * mask.size and inside_share >= conf["split_inside"] and distinct:
                masks.append(mask)
        if len(masks) < 2:
            out.append(c)
            continue
        out += [Candidate(c.kind, c.recording, c.frame, fs.to_source(box_of(mask)),
                          float(mask.mean()), c.score, c.veto) for mask in masks]
    return out


def click_parts(conf: dict, proposals: list[Proposal], frames: dict[str, FrameSet], segmenter: str,
                restrict: bool = True) -> None:
    """Sets the click (``Candidate.point``) of each sighting of a confirmed proposal of a kind in ``clicked``
    (appeared) whose region's box prompts only a part of an object (:func:`_click_on_whole`): a cross-view
    comparison marks only the part of an object whose colour differs from what the reference shows there
    (the top of a brown box on a brown shelf). A split region's candidate (boxed by its own mask) stays."""
    todo = sorted(((c.recording, c.frame, c) for p in proposals if p.confirmed and p.kind in conf["clicked"]
                   for c in p.sightings if c.pixels is not None), key=lambda t: t[:2])
    keyframes = _KeyframePredictor(segmenter, restrict)
    for rec, frame, c in todo:
        fs = frames[rec]
        w = fs.working_frame_of(frame)
        if w is not None:
            c.point = _click_on_whole(conf, keyframes.on(fs, w), fs, w, c)


def _click_on_whole(conf: dict, predictor: Predictor, fs: FrameSet, w: int,
                    c: Candidate) -> tuple[float, float] | None:
    """A click at the region's deepest point (source pixels) where its box prompts a part of an object: the
    click's mask holds the box's mask (≥ ``part_held`` of it) and more, but not far more (``part_grown``: >
    the first, ≤ the second × its area; a far larger mask has run onto the wall or table the region lies
    on); else None."""
    box = fs.to_working(c.box)
    point = deepest(c.pixels)
    click = fs.to_working((*point, *point))[:2]
    by_box, _ = predictor.best_mask(box)
    by_click, _ = predictor.best_mask(points=(click,), labels=(1,))
    held = (by_box & by_click).sum() >= conf["part_held"] * by_box.sum()
    grown = conf["part_grown"][0] * by_box.sum() < by_click.sum() <= conf["part_grown"][1] * by_box.sum()
    return point if held and grown else None
