"""Automatic change discovery: the changed objects proposed without prompts, confirmed over frames.

The evidence is learned, not pixel differences (those fire on every lighting change): the bundled
VSCDNet marks what its query frames show that its reference frames do not, and it runs with any
roles.

* **disappeared**: VSCDNet with the *query* recording as reference and the *auxiliary* recording
  as query marks, on auxiliary keyframes, what the query no longer holds (a near-same-view
  comparison: the auxiliary path replays the query's);
* **appeared**: VSCDNet with the reference as reference and the query as query marks, on query
  keyframes, what the reference does not hold (cross-view).

Each keyframe's mask (the model's calibrated threshold, regions ≥ ``min_area`` of the frame, marks less
than ``close_gap`` of its shorter side apart joined) gives one candidate box per region — per object where the
segmenter finds several objects in one region (:func:`separate`: VSCDNet's blobs run neighbouring changed
objects together). Candidates on neighbouring keyframes of one recording are the same object when the
feature motion between the two frames carries one box onto the other (box IoU ≥ ``link_iou``; the carried
box cut by the frame's border, as the region there is). A group is **confirmed** when it is seen on ≥
``confirm_frames`` keyframes (fewer on a recording with fewer keyframes than ``keyframes``:
:func:`needed`) or once with a mean probability at the proposing model's own bar (its model.json's
``sighting_score``; ``confirm_score`` for a folder without one: :func:`grouping.confirm_score`); it becomes
an object prompted on every keyframe it was seen on — by the region's box, or by a click at the region's
deepest point where that box prompts only a part of an object (:func:`click_parts`) — and is propagated like a person's
prompt. A propagated object is then checked against the evidence once more (:func:`keyframe_evidence`):
where VSCDNet marks its mask (mean probability inside ≥ ``min_evidence``; ≥ ``clicked_evidence`` on a
keyframe prompted by a click on a part: :func:`evidence_bars`) on fewer than half of its keyframes, the
segmenter has taken an unchanged thing — a wall a false alarm touched, an unchanged object next to a loose
box — and it is rejected. The other groups are kept as rejected candidates for the
reviewer. Proposed objects are numbered from ``first_id`` (128).

The steps, one module each: ``change_maps`` (the stage: VSCDNet's runs, written to a file), ``regions`` (pure:
a map's regions and candidates), ``parts`` (the segmenter on a region: split it, or click on the whole object),
``grouping`` (candidates linked into proposals), ``evidence`` (VSCDNet's marks inside a track), ``source`` (the
mask source that turns confirmed groups into tracks); ``records`` holds the records and their status.
"""

from annotator.label.proposals.records import Candidate, Proposal, Status
from annotator.label.proposals.source import ProposalSource

__all__ = ["Candidate", "Proposal", "ProposalSource", "Status", "confs"]

confs = {"vscdnet": {"model": "bundled", "keyframes": 32, "min_area": 0.002, "link_iou": 0.3, "link_gap": 2,
                     "confirm_frames": 3, "confirm_score": 0.9, "veto": 0.5, "min_evidence": 0.5, "split_seeds": 4,
                     "split_gap": 0.25, "split_inside": 0.7, "merge_iou": 0.5, "first_id": 128, "max_objects": 128,
                     "clicked": ["appeared"], "part_held": 0.8, "part_grown": [1.1, 6.0],
                     "close_gap": 0.03, "clicked_evidence": 0.25,
                     "min_marked_share": 0.5, "distinct_iou": 0.5, "split_min_depth": 2.0, "link_views": 3}}
# How each setting was chosen (on which validation pairs, with what figures): CHANGELOG.md, "Proposals' settings".
# min_marked_share (a tracked proposal's keyframes VSCDNet must mark), distinct_iou (two split masks are one object
# above it), split_min_depth (px: a region's peak too shallow to click): set before measuring, not tuned.

