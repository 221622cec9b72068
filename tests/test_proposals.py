"""Automatic change discovery: candidates from VSCDNet's change masks, confirmed over keyframes,
propagated like prompts; a prompts file removes, overrides and corrects proposals; the review and
the labels say what was proposed, confirmed and rejected; scoring VSCDNet on its own proposals says so."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from rerun.chunk import RrdReader

from annotator.cli import main as cli
from pipelines.pair import pipeline
from annotator.eval import labels as eval_labels
from annotator.io.atomic import write_json
from annotator.io.pairs import read_meta
from annotator.label.prompts import Prompts, dump
from annotator.ingest import FrameSet
from annotator.label.propagate import confs as propagate_confs
from annotator.label.prompts import FramePrompt
from annotator.boxes import box_iou
from annotator.label.proposals import Candidate, Proposal, ProposalSource, Status, change_maps, confs
from annotator.label.proposals.change_maps import ChangeMaps
from annotator.label.proposals.evidence import evidence_bars, keyframe_evidence, unmarked
from annotator.label.proposals.grouping import group, needed
from annotator.label.proposals.parts import click_parts, separate
from annotator.label.proposals.regions import candidates, deepest, regions
from annotator.metrics import iou
from annotator.segment.onnx_models import Embedding, OnnxSegmenter, Prediction
from annotator.segment.predictor import Predictor
from annotator.label.tracks import ObjectTrack
from annotator.label.union import UNMARKED
from annotator.geometry import PinholeCamera
from annotator.reconstruction.model import Model3D
from annotator.reconstruction.coverage import ViewCoverage
from annotator.reconstruction.coverage import confs as coverage_confs

EXAMPLE = Path(__file__).parent.parent / "examples" / "pair_0000"
RUN = ["--query", str(EXAMPLE / "query.mp4"), "--aux", str(EXAMPLE / "auxiliary.mp4"), "--ref",
       str(EXAMPLE / "reference.mp4"), "--intrinsics", "277.128,277.128,159.5,119.5", "--warp", "homography"]


def test_regions_of_a_change_map_are_boxes_with_their_mean_probability():
    prob = np.zeros((100, 200), np.float32)
    prob[10:30, 20:60] = 0.9  # 800 px
    prob[70:72, 150:152] = 0.95  # 4 px: below the minimum area
    (box, area, score, pixels), = regions(prob, threshold=0.5, min_area=0.01)
    assert box == (20.0, 10.0, 60.0, 30.0) and area == 800 / 20000 and abs(score - 0.9) < 1e-6
    assert pixels.sum() == 800 and pixels[10:30, 20:60].all()
    assert box_iou(box, (40.0, 10.0, 80.0, 30.0)) == 1 / 3


def test_marks_a_thin_gap_apart_are_one_region_and_its_box_holds_both():
    prob = np.zeros((100, 200), np.float32)
    prob[10:30, 20:60] = 0.9  # a striped object's two bands, VSCDNet missing the stripe between (4 px)
    prob[34:50, 20:60] = 0.9
    prob[10:50, 100:140] = 0.9  # another object 40 px away
    assert len(regions(prob, 0.5, 0.01)) == 3
    joined, other = regions(prob, 0.5, 0.01, close=6)
    assert joined[0] == (20.0, 10.0, 60.0, 50.0) and joined[3].sum() == 1440 and not joined[3][30:34].any()
    assert other[0] == (100.0, 10.0, 140.0, 50.0)
    assert round(confs["vscdnet"]["close_gap"] * 240) == 7  # 320 × 240 maps: gaps below 7 px are closed


def _maps_and_frames() -> tuple[ChangeMaps, FrameSet]:
    """Appeared-run maps on source keyframes 0, 10, 20 (200 × 100 px) and working frames at half size taken
    every 2nd source frame: a keyframe's working frame is source frame 10 -> working frame 5."""
    probs = np.zeros((3, 100, 200), np.uint8)
    probs[:, :, :100] = 255  # the left half changed on every keyframe
    probs[1, :, 100:] = 230  # keyframe 10: the right half 0.9
    frames = FrameSet("query", Path("unused"), "query.mp4", list(range(0, 21, 2)), (100, 50), (200, 100), 15.0, 21)
    return ChangeMaps(0.5, {"appeared": [0, 10, 20]}, {"appeared": probs}), frames


def _track(oid: int, masks: dict[int, slice]) -> ObjectTrack:
    track = ObjectTrack(oid, "appeared", "query")
    for w, cols in masks.items():
        mask = np.zeros((50, 100), bool)
        mask[10:40, cols] = True
        track.masks[w], track.scores[w] = mask, 0.9
    return track


def test_frames_nearest_to_an_unmarked_keyframe_are_flagged_for_review():
    maps, frames = _maps_and_frames()
    track = _track(1, {w: slice(60, 90) for w in range(11)})  # right half: marked only on keyframe 10 (working 5)
    values = keyframe_evidence(track, maps, frames)
    assert unmarked(track, {w: v >= 0.5 for w, v in values.items()}) == {0, 1, 2, 8, 9, 10}  # 3-7: nearest to 5
    bars = {0: 0.5, 5: 0.95, 10: 0.0}  # per keyframe
    assert unmarked(track, {w: v >= bars[w] for w, v in values.items()}) == {0, 1, 2, 3, 4, 5, 6, 7}
    assert unmarked(track, {}) == set()


def test_evidence_is_the_change_probability_inside_the_mask_on_each_keyframe():
    maps, frames = _maps_and_frames()
    assert maps.on("appeared", 11) is None and maps.on("veto", 0) is None
    assert abs(maps.on("appeared", 10)[0, 150] - 230 / 255) < 1e-6
    # masks on the right half: 0 on keyframe 0, 0.9 on keyframe 10, 0 on keyframe 20; working frame 3 (source 6)
    # is no keyframe and does not count
    right = _track(1, {0: slice(60, 90), 3: slice(0, 50), 5: slice(60, 90), 10: slice(60, 90)})
    values = keyframe_evidence(right, maps, frames)
    assert sorted(values) == [0, 5, 10] and values[0] == values[10] == 0.0 and abs(values[5] - 230 / 255) < 1e-6
    half = _track(2, {0: slice(40, 60)})  # half on the changed side
    assert abs(keyframe_evidence(half, maps, frames)[0] - 0.5) < 0.03
    assert keyframe_evidence(_track(3, {1: slice(10, 40)}), maps, frames) == {}  # on no keyframe


def test_objects_vscdnet_marks_on_fewer_than_half_their_keyframes_are_rejected_unless_corrected(tmp_path):
    maps, frames = _maps_and_frames()
    source = ProposalSource(confs["vscdnet"], {}, Prompts(), "bundled", {}, {}, tmp_path)
    tracks = [_track(128, {0: slice(10, 40), 5: slice(10, 40), 10: slice(10, 40)}),  # on the changed half
              _track(129, {0: slice(60, 90), 5: slice(60, 90), 10: slice(60, 90)}),  # marked on keyframe 10 only
              _track(130, {0: slice(92, 100), 5: slice(92, 100), 10: slice(92, 100)}),  # the same, apart
              _track(131, {0: slice(40, 50), 10: slice(50, 58)})]  # right where seen, carried off: 1 of 2
    box = Candidate("appeared", "query", 0, (0.0, 0.0, 1.0, 1.0), 0.01, 0.95)
    proposed = {t.id: Proposal("appeared", "query", [0, 10, 20], box, 0.95, t.id) for t in tracks}
    proposed[130].decide(Status.CORRECTED)
    source.proposals = list(proposed.values())
    kept = source._merged(tracks, proposed, {"query": frames}, maps)
    assert [t.id for t in kept] == [128, 130, 131]
    assert not proposed[129].confirmed and proposed[129].status is Status.UNCHANGED
    assert "1 of 3 keyframes" in proposed[129].note
    assert proposed[128].evidence == 1.0 and proposed[131].evidence == 0.5
    assert abs(proposed[129].record()["evidence"] - 1 / 3) < 1e-3


def test_a_keyframe_prompted_by_a_click_on_a_part_needs_less_of_the_whole_mask_marked(tmp_path):
    """The click was chosen because VSCDNet marks only a part of the object: on that keyframe the whole object's
    mask is judged against ``clicked_evidence``, elsewhere against ``min_evidence``."""
    conf = confs["vscdnet"]
    maps, frames = _maps_and_frames()
    # masks on columns 44-60 of the working frame: 6 of 16 columns on the changed half, a mean of 0.375 on
    # keyframes 0 and 20 (between the two bars); columns 47-60: 3 of 13, 0.23 (below both)
    assert 0.23 < conf["clicked_evidence"] < 0.375 < conf["min_evidence"]
    verdicts = {}
    for columns, clicked in ((slice(44, 60), True), (slice(44, 60), False), (slice(47, 60), True)):
        sightings = [Candidate("appeared", "query", f, (0.0, 0.0, 1.0, 1.0), 0.01, 0.95,
                               point=(50.0, 20.0) if clicked else None) for f in (0, 20)]
        p = Proposal("appeared", "query", [0, 20], sightings[0], 0.95, 128, sightings=sightings)
        source = ProposalSource(conf, {}, Prompts(), "bundled", {}, {}, tmp_path)
        source.proposals = [p]
        kept = source._merged([_track(128, {0: columns, 10: columns})], {128: p}, {"query": frames}, maps)
        verdicts[columns.start, clicked] = p.status, p.evidence, kept[0].unmarked if kept else None
    assert verdicts[44, True] == (Status.CONFIRMED, 1.0, set())  # kept, and no frame flagged
    for case in ((44, False), (47, True)):  # judged against min_evidence; below both bars
        status, evidence, _ = verdicts[case]
        assert status is Status.UNCHANGED and evidence == 0.0
    p = Proposal("appeared", "query", [0], Candidate("appeared", "query", 0, (0.0, 0.0, 1.0, 1.0), 0.01, 0.95,
                                                     point=(1.0, 1.0)), 0.95, 128)
    p.sightings = [p.best]
    assert evidence_bars(conf, p, frames, {0: 0.4, 5: 0.9}) == {0: conf["clicked_evidence"], 5: conf["min_evidence"]}


class _Keypoints:
    """The query's keypoints per working frame (what the coverage test reads of a FeatureSet)."""

    def __init__(self, xy: np.ndarray):
        self.xy = xy

    def keypoints(self, frame: int) -> np.ndarray:
        return self.xy


def _coverage(registered: int) -> ViewCoverage:
    """A model whose query keyframes (working 0, 5, 10) observe points A (keypoints at working x 15-20, inside
    the left tracks' masks) 2 m in front of the reference's cameras, and points B (x 35-40) behind them;
    ``registered`` of the reference's 4 keyframes are placed."""
    camera = PinholeCamera(50.0, 50.0, 49.5, 24.5, 100, 50)
    points = np.array([[x, y, 2.0] for x in (-0.1, 0.1) for y in (-0.1, 0.1)] +
                      [[x, y, -2.0] for x in (-0.1, 0.1) for y in (-0.1, 0.1)])
    xy = np.array([[15, 20], [16, 22], [18, 25], [20, 30], [35, 20], [36, 22], [38, 25], [40, 30]], np.float32)
    model = Model3D(True, "exact", camera, {"query": {w: np.eye(4) for w in (0, 5, 10)}}, points,
                    {("query", w): (np.arange(8), np.arange(8)) for w in (0, 5, 10)})
    return ViewCoverage(coverage_confs["default"], "reference", model, [0, 1, 2, 3],
                        {k: np.eye(4) for k in range(registered)}), xy


def test_an_appeared_object_no_reference_view_shows_is_rejected_unless_corrected(tmp_path):
    """VSCDNet marks whatever stands where the reference never looked: an appeared object whose 3-D points lie
    in no reference view is rejected as "not seen in the reference" — only where enough of the reference's
    views are known, never against a person's correction, and kept where the prompts file says "keep"."""
    maps, frames = _maps_and_frames()
    cases = ((3, set(), [128, 130]), (2, set(), [128, 129, 130]), (3, {129}, [128, 129, 130]))
    for registered, keep, kept_ids in cases:
        coverage, xy = _coverage(registered)
        source = ProposalSource(confs["vscdnet"], {}, Prompts(keep=keep), "bundled", {}, {"query": _Keypoints(xy)},
                                tmp_path, coverage=coverage)
        tracks = [_track(128, {w: slice(10, 25) for w in (0, 5, 10)}),  # points A: in the reference's view
                  _track(129, {w: slice(30, 45) for w in (0, 5, 10)}),  # points B: behind every reference camera
                  _track(130, {w: slice(34, 41) for w in (0, 5, 10)})]  # the same points, another object
        box = Candidate("appeared", "query", 0, (0.0, 0.0, 1.0, 1.0), 0.01, 0.95)
        proposed = {t.id: Proposal("appeared", "query", [0, 10, 20], box, 0.95, t.id)
                    for t in tracks}
        proposed[130].decide(Status.CORRECTED)
        source.proposals = list(proposed.values())
        kept = source._merged(tracks, proposed, {"query": frames}, maps)
        assert [t.id for t in kept] == kept_ids
        if keep:  # the person's word: kept, saying what the check would have done
            assert proposed[129].confirmed and proposed[129].in_reference is False
            assert proposed[129].status is Status.KEPT
            assert proposed[129].note.startswith("confirmed, kept by the prompts file (else rejected: not seen")
        elif registered == 3:
            assert proposed[128].in_reference is True and proposed[128].record()["in_reference"] is True
            assert not proposed[129].confirmed and proposed[129].in_reference is False
            assert proposed[129].status is Status.NOT_IN_REFERENCE
        else:  # half the reference's views unknown: "no view shows it" means nothing
            assert not coverage.usable and proposed[129].in_reference is None and proposed[129].confirmed


def test_view_coverage_counts_the_points_inside_each_placed_view():
    coverage, _ = _coverage(3)
    front, behind = coverage.model.points[:4], coverage.model.points[4:]
    assert coverage.usable and coverage.registered_share == 0.75
    assert coverage.shares(front).tolist() == [1.0, 1.0, 1.0] and coverage.shares(behind).tolist() == [0.0] * 3
    assert coverage.sees(front) is True and coverage.sees(behind) is False
    assert coverage.sees(np.concatenate([front[:1], behind])) is False  # 1 of 5 points: below min_share
    wide = np.array([[0.0, 0.0, 2.0], [3.0, 0.0, 2.0]])  # the second projects far right of the image
    assert coverage.shares(wide).tolist() == [0.5] * 3 and coverage.sees(wide) is True
    assert coverage.sees(np.zeros((0, 3))) is None


def test_the_review_shows_the_placed_reference_views_and_each_proposals_verdict(tmp_path):
    import rerun as rr

    from annotator.label import review

    coverage, _ = _coverage(3)
    stream = rr.RecordingStream("test")
    stream.save(str(tmp_path / "review.rrd"))
    review._log_3d(stream, coverage.model, coverage)
    stream.flush()
    stream.disconnect()
    entities = {chunk.entity_path for chunk in RrdReader(tmp_path / "review.rrd").stream()}
    assert {f"/world/reference_views/{i:06d}" for i in range(3)} <= entities
    assert "/world/reference_views/000003" not in entities and "/world/cameras/query/000000" in entities
    box = Candidate("appeared", "query", 0, (0.0, 0.0, 1.0, 1.0), 0.01, 0.95)
    rows = [Proposal("appeared", "query", [0], box, 0.95, 128, in_reference=True),
            Proposal("appeared", "query", [0], box, 0.95, 129, Status.NOT_IN_REFERENCE, in_reference=False),
            Proposal("disappeared", "auxiliary", [0], box, 0.95, 130)]
    table = review._proposal_table({"method": "vscdnet", "model": "bundled", "candidates": [p.record() for p in rows]})
    lines = table.splitlines()
    assert "| in the reference |" in lines[2]
    assert "| seen | confirmed |" in lines[4] and "| never seen | rejected: not seen" in lines[5]
    assert "| - | confirmed |" in lines[6]


def test_the_review_shows_the_click_that_prompted_a_proposal_at_the_working_resolution():
    from annotator.label import review

    _, frames = _maps_and_frames()  # working frames at half the source size
    clicked = Candidate("appeared", "query", 10, (80.0, 20.0, 120.0, 60.0), 0.01, 0.95, point=(100.0, 30.0))
    boxed = Candidate("appeared", "query", 10, (10.0, 20.0, 50.0, 60.0), 0.01, 0.95)
    record = {"candidates": [Proposal("appeared", "query", [10], c, 0.95, 128 + k).record()
                             for k, c in enumerate((clicked, boxed))]}
    (a, b), = review._candidate_boxes(record, frames).values()
    assert a["click"] == [50.0, 15.0] and a["box"] == [40.0, 10.0, 60.0, 30.0] and b["click"] is None
    points = review._clicks_at([a, b])
    assert np.asarray(points.positions.as_arrow_array().to_pylist()).tolist() == [[50.0, 15.0]]


def test_an_appeared_region_touching_a_disappeared_objects_place_is_cut_to_the_appeared_part():
    prob = np.zeros((3, 100, 200), np.uint8)
    prob[:, 20:60, 20:120] = 240  # one region: an appeared object (x 20-80) touching a disappeared one's place
    prob[:, 70:90, 150:190] = 240  # the place of a disappeared object alone
    veto = np.zeros_like(prob)
    veto[:, 20:60, 80:120] = 250
    veto[:, 70:90, 150:190] = 250
    maps = ChangeMaps(0.5, {"appeared": [0, 1, 2], "veto": [0, 1, 2]}, {"appeared": prob, "veto": veto})
    found = candidates(confs["vscdnet"], maps)
    assert len(found) == 6 and all(c.kind == "appeared" and c.recording == "query" for c in found)
    cut = [c for c in found if c.box[0] == 20]
    assert len(cut) == 3 and all(c.box == (20.0, 20.0, 80.0, 60.0) and c.veto == 0 for c in cut)
    place = [c for c in found if c.box[0] == 150]
    assert all(c.box == (150.0, 70.0, 190.0, 90.0) and c.veto > confs["vscdnet"]["veto"] for c in place)


def _two_objects_frame(tmp_path: Path, recording: str = "auxiliary") -> FrameSet:
    """One working frame (160 × 120, its own source size): a red and a blue block a little apart on grey."""
    image = np.full((120, 160, 3), 128, np.uint8)
    image[40:80, 30:70] = (200, 30, 30)
    image[40:80, 80:120] = (30, 30, 200)
    root = tmp_path / "frames"
    root.mkdir()
    cv2.imwrite(str(root / "000000.png"), image[..., ::-1])
    return FrameSet(recording, root, f"{recording}.mp4", [0], (160, 120), (160, 120), 15.0, 1)


class ColourRegions(OnnxSegmenter):
    """A stand-in segmenter for the flat-coloured frames of these tests: a click (or a box's centre) gets the
    connected region of its pixel's colour (a box's cut to the box). The split and the clicks are the proposals'
    logic, tested here on exact masks; the bundled model, trained on real photos too, takes two flat blocks 10 px
    apart for one thing on a click (its model card), which no real image is."""

    name = "colour regions"
    clicks_single_mask = True

    def embed(self, image):
        return Embedding({"image": image}, image.shape[:2])

    def decode(self, embedding, prompts, multimask):
        image = embedding.tensors["image"].astype(int)
        out = []
        for p in prompts:
            x0, y0, x1, y1 = (None if p.box is None else [int(round(v)) for v in p.box]) or (0, 0, 0, 0)
            x, y = (int(round(v)) for v in p.points[0]) if p.points is not None else ((x0 + x1) // 2, (y0 + y1) // 2)
            same = (np.abs(image - image[y, x]).sum(2) < 40).astype(np.uint8)
            _, regions = cv2.connectedComponents(same)
            mask = regions == regions[y, x]
            if p.box is not None:
                inside = np.zeros_like(mask)
                inside[y0:y1, x0:x1] = True
                mask &= inside
            k = 3 if multimask else 1
            out.append(Prediction(np.repeat(mask[None], k, 0), np.full(k, 0.9, np.float32),
                                  np.zeros((k, 256, 256), np.float32)))
        return out


def test_a_region_holding_two_objects_is_split_into_one_candidate_each(tmp_path):
    frames = {"auxiliary": _two_objects_frame(tmp_path)}
    both = np.zeros((120, 160), bool)
    both[38:82, 28:122] = True  # VSCDNet's blob over both blocks and the gap
    one = np.zeros((120, 160), bool)
    one[40:80, 30:70] = True
    blob = Candidate("disappeared", "auxiliary", 0, (28.0, 38.0, 122.0, 82.0), float(both.mean()), 0.9, pixels=both)
    single = Candidate("disappeared", "auxiliary", 0, (30.0, 40.0, 70.0, 80.0), float(one.mean()), 0.9, pixels=one)
    parts = separate(confs["vscdnet"], [blob], frames, ColourRegions())
    assert len(parts) == 2 and all(p.kind == "disappeared" and p.frame == 0 and p.score == 0.9 for p in parts)
    boxes = sorted(p.box for p in parts)
    assert box_iou(boxes[0], (30, 40, 70, 80)) > 0.8 and box_iou(boxes[1], (80, 40, 120, 80)) > 0.8
    assert separate(confs["vscdnet"], [single], frames, ColourRegions()) == [single]  # one object: kept as it is


def test_an_appeared_region_that_holds_part_of_an_object_is_prompted_by_a_click_that_finds_the_whole(tmp_path):
    frames = {"query": _two_objects_frame(tmp_path, "query")}
    red = np.zeros((120, 160), bool)
    red[40:80, 30:70] = True
    top = np.zeros((120, 160), bool)
    top[40:54, 30:70] = True  # VSCDNet marks the block's top only (its sides match what the reference shows)
    wall = np.zeros((120, 160), bool)
    wall[100:108, 136:146] = True  # a false alarm on the grey wall: a click there takes much of the wall

    def proposal(kind: str, pixels: np.ndarray, confirmed: bool = True) -> Proposal:
        ys, xs = np.nonzero(pixels)
        box = (float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1))
        seen = Candidate(kind, "query", 0, box, float(pixels.mean()), 0.94, pixels=pixels)
        return Proposal(kind, "query", [0], seen, 0.94, 128, Status.CONFIRMED if confirmed else Status.UNCONFIRMED,
                        sightings=[seen])

    part, whole, gone, alarm, unconfirmed = (proposal("appeared", top), proposal("appeared", red),
                                             proposal("disappeared", top), proposal("appeared", wall),
                                             proposal("appeared", top, confirmed=False))
    click_parts(confs["vscdnet"], [part, whole, gone, alarm, unconfirmed], frames, ColourRegions())
    assert part.best.box == (30.0, 40.0, 70.0, 54.0) and part.best.point == (49.0, 46.0)  # the ridge's centre
    assert part.prompt().prompts == (FramePrompt(0, points=((49.0, 46.0),), labels=(1,)),)
    assert part.record()["click"] == [49.0, 46.0]
    predictor = Predictor(ColourRegions(), refine=False)
    predictor.set_image(np.ascontiguousarray(frames["query"].image(0)))
    by_box, _ = predictor.best_mask(part.best.box)
    clicked = part.prompt().prompts[0]
    by_click, _ = predictor.best_mask(clicked.box, clicked.points, clicked.labels)
    assert iou(by_box, red) < 0.5 < 0.9 < iou(by_click, red)  # the box prompts a part, the click the block
    # a region that boxes its whole object, a disappeared one (a near-same view) and an unconfirmed one keep
    # their boxes; so does a false alarm whose click runs far beyond its box
    assert whole.best.point is None and gone.best.point is None and unconfirmed.best.point is None
    assert whole.prompt().prompts == (FramePrompt(0, whole.best.box),) and whole.record()["click"] is None
    on_wall, _ = predictor.best_mask(points=(deepest(wall),), labels=(1,))
    assert on_wall.sum() > confs["vscdnet"]["part_grown"][1] * wall.sum() and alarm.best.point is None


def test_the_deepest_point_of_a_region_lies_on_it_even_where_its_centroid_does_not():
    ring = np.zeros((60, 60), bool)
    ring[10:50, 10:50] = True
    ring[20:40, 20:40] = False  # a frame around a hole: the centroid (29.5, 29.5) is in the hole
    x, y = deepest(ring)
    assert ring[int(y), int(x)] and not ring[29, 29]
    assert min(x - 10, 49 - x, y - 10, 49 - y, max(20 - x, x - 39, 20 - y, y - 39)) >= 4  # mid-band, 10 px wide


class _PanningFeatures:
    """Features of a camera panning left: the scene moves 24 px right per source frame (identical descriptors,
    so every keypoint matches itself)."""

    def __init__(self):
        grid = np.stack(np.meshgrid(np.arange(0, 320, 16), np.arange(0, 240, 16)), -1).reshape(-1, 2)
        self.grid, self.desc = grid.astype(np.float32), np.eye(len(grid), dtype=np.float32)

    def keypoints(self, frame: int) -> np.ndarray:
        return self.grid + np.float32([24 * frame, 0])

    def descriptors(self, frame: int) -> np.ndarray:
        return self.desc


def test_an_object_leaving_the_frame_is_linked_to_its_cut_region_on_the_next_keyframe():
    boxes = {0: (153.0, 177.0, 214.0, 216.0), 3: (226.0, 183.0, 288.0, 224.0), 6: (297.0, 194.0, 320.0, 223.0)}
    found = [Candidate("appeared", "query", f, b, 0.02, 0.95) for f, b in boxes.items()]  # kf 6: cut by the border
    frames = {"query": FrameSet("query", Path("unused"), "query.mp4", list(range(7)), (320, 240), (320, 240), 15.0, 7)}
    maps = ChangeMaps(0.5, {"appeared": list(range(0, 96, 3))}, {})  # 32 keyframes: 3 sightings needed
    features = {"query": _PanningFeatures()}
    (proposal,) = group(confs["vscdnet"], found, maps, frames, features, propagate_confs["default"])
    assert proposal.frames == [0, 3, 6] and proposal.confirmed and proposal.id == confs["vscdnet"]["first_id"]


def test_confirmation_asks_fewer_keyframes_of_a_recording_that_has_few():
    def maps(n: int) -> ChangeMaps:
        return ChangeMaps(0.5, {"appeared": list(range(n))}, {"appeared": np.zeros((n, 4, 4), np.uint8)})

    conf = confs["vscdnet"]
    assert conf["keyframes"] == 32 and conf["confirm_frames"] == 3
    assert [needed(conf, maps(n), "appeared") for n in (4, 6, 16, 26, 28, 32)] == [2, 2, 2, 2, 3, 3]  # ObChange: 4-6
    assert needed(dict(conf, confirm_frames=5), maps(16), "appeared") == 2  # never below 2
    assert needed(dict(conf, confirm_frames=5), maps(32), "appeared") == 5


def test_change_maps_are_cached_on_the_recordings_and_the_model(tmp_path, monkeypatch):
    recordings = {r: EXAMPLE / f"{r}.mp4" for r in ("reference", "query", "auxiliary")}
    maps = change_maps.main(confs["vscdnet"], recordings, tmp_path, progress=False)
    assert set(maps.frames) == {"appeared", "disappeared", "veto"}
    assert all(maps.probs[r].dtype == np.uint8 and len(maps.probs[r]) == len(maps.frames[r]) for r in maps.frames)
    # an auxiliary that is the reference itself gives no veto run (it would veto every appeared object)
    same = dict(recordings, auxiliary=recordings["reference"])
    assert set(change_maps.main(confs["vscdnet"], same, tmp_path / "same", progress=False).frames) == \
        {"appeared", "disappeared"}

    import vscd_model.predict

    def no_prediction(*args, **kwargs):
        raise AssertionError("VSCDNet ran again")

    monkeypatch.setattr(vscd_model.predict, "predict_pair", no_prediction)
    again = change_maps.main(confs["vscdnet"], recordings, tmp_path, progress=False)
    assert again.frames == maps.frames and all((again.probs[r] == maps.probs[r]).all() for r in maps.frames)
    with pytest.raises(AssertionError, match="ran again"):  # other recordings: another key
        change_maps.main(confs["vscdnet"], dict(recordings, query=recordings["auxiliary"]), tmp_path, progress=False)


def test_the_proposals_run_the_vscdnet_the_command_names(tmp_path):
    out = tmp_path / "run"
    assert cli(["-q", "pair", *RUN, "--proposals-model", "bundled-real", "--keyframes", "3", "--out", str(out)]) == 0
    assert _labels(out)["proposals"]["model"] == "bundled-real"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["proposals_model"] == "bundled-real" and "VSCDNet bundled-real" in pipeline.table(summary)
    saved = np.load(out / "work" / "proposals" / "change_maps.npz")
    recordings = {r: EXAMPLE / f"{r}.mp4" for r in ("reference", "query", "auxiliary")}
    for model, same in (("bundled-real", True), ("bundled", False)):
        maps = change_maps.main(dict(confs["vscdnet"], model=model), recordings, tmp_path / model, progress=False)
        assert np.array_equal(saved["probs_appeared"], maps.probs["appeared"]) == same


def _labels(out: Path) -> dict:
    return json.loads((out / "labels" / "labels.json").read_text())


def test_pair_without_prompts_proposes_the_changed_objects_and_a_prompts_file_wins(tmp_path, capsys):
    out = tmp_path / "run"
    assert cli(["-q", "pair", *RUN, "--out", str(out)]) == 0
    capsys.readouterr()
    index = _labels(out)
    candidates = index["proposals"]["candidates"]
    objects = {int(k): v for k, v in index["objects"].items()}
    assert objects and all(o["source"].startswith("proposal (vscdnet)") for o in objects.values())
    assert {c["id"] for c in candidates if c["status"] == "confirmed"} == set(objects)
    assert any(c["status"].startswith("rejected") for c in candidates)  # kept for the reviewer
    assert all(c["evidence"] >= confs["vscdnet"]["min_evidence"] for c in candidates if c["status"] == "confirmed")
    for q, rec in enumerate(index["frames"]):  # the reviewer's flag where VSCDNet does not mark an object's mask
        for oid, detail in rec["details"].items():
            if objects[int(oid)]["kind"] == "appeared":
                assert (UNMARKED in detail["flags"]) == (q in objects[int(oid)].get("unmarked_frames", []))
    scored = eval_labels.score_pair(EXAMPLE, out / "labels", [])
    assert scored["object_recall"] >= 0.6 and scored["f1"] >= 0.6  # measured: 1.00, 0.84 (before the split: 0.83, 0.71)

    entities = {chunk.entity_path for chunk in RrdReader(out / "review.rrd").stream()}
    assert "/proposals" in entities and "/query/candidates" in entities

    # a person removes one proposal and boxes a changed object a proposal also found
    removed = min(objects)
    oracle = eval_labels.oracle_prompts(EXAMPLE, read_meta(EXAMPLE))
    found = {g: v for g, v in scored["object_iou"].items() if v >= 0.5}
    person = next(o for o in oracle.objects if str(o.id) in found)
    prompts = tmp_path / "prompts.json"
    write_json(prompts, dump(Prompts([person], remove={removed})))
    assert cli(["-q", "pair", *RUN, "--prompts", str(prompts), "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    again = _labels(out)
    status = {c["id"]: c["status"] for c in again["proposals"]["candidates"] if c["id"]}
    assert status[removed] == "removed by the prompts file" and str(removed) not in again["objects"]
    assert again["objects"][str(person.id)]["source"] == "prompt"
    assert any(s.startswith(f"dropped: a person's object is there (id {person.id})") for s in status.values())
    assert summary["recomputed_objects"] == [person.id]  # the proposals' tracks came from their cache

    assert cli(["-q", "score", "--labels", str(out / "labels"), "--model", "bundled", "--ref",
                str(EXAMPLE / "reference.mp4"), "--query", str(EXAMPLE / "query.mp4")]) == 0
    text = capsys.readouterr().out
    assert "biased toward the model" in text
    assert json.loads(text.strip().splitlines()[-1])["pairs"][0]["biased"]


class _SweepFeatures:
    """Six photos of a room: photos 0 and 4 show the same place (the same keypoints and descriptors), and so do
    1 and 5; the others share nothing with any photo."""

    shows = {0: 0, 1: 1, 2: 2, 3: 3, 4: 0, 5: 1}  # photo -> the place it shows

    def __init__(self):
        grid = np.stack(np.meshgrid(np.arange(8, 320, 24), np.arange(8, 240, 24)), -1).reshape(-1, 2)
        self.grid, self.n = grid.astype(np.float32), len(grid)

    def keypoints(self, frame: int) -> np.ndarray:
        return self.grid

    def descriptors(self, frame: int) -> np.ndarray:
        return np.eye(4 * self.n, dtype=np.float32)[self.shows[frame] * self.n:(self.shows[frame] + 1) * self.n]

    def global_descriptors(self) -> np.ndarray:
        return np.stack([np.eye(6, dtype=np.float32)[self.shows[f]] for f in range(6)])


def test_a_photo_sweep_links_sightings_far_apart_and_keeps_a_confident_single_view():
    """Photos 0 and 4 see one place: the object there is one proposal seen twice, though 4 photos apart (retrieval
    finds the pair). A confident sighting on photo 2, whose place no other photo shows, is kept as a single view;
    one on photo 1, whose place photo 5 shows unmarked, is not."""
    box = (100.0, 80.0, 160.0, 140.0)
    found = [Candidate("appeared", "query", 0, box, 0.02, 0.8), Candidate("appeared", "query", 4, box, 0.02, 0.8),
             Candidate("appeared", "query", 2, box, 0.02, 0.95), Candidate("appeared", "query", 1, box, 0.02, 0.95)]
    frames = {"query": FrameSet("query", Path("unused"), "photos", list(range(6)), (320, 240), (320, 240), None, 6)}
    maps = ChangeMaps(0.5, {"appeared": list(range(6))}, {})  # 6 keyframes: 2 sightings needed
    features = _SweepFeatures()
    conf = confs["vscdnet"]
    proposals = group(conf, found, maps, frames, {"query": features}, propagate_confs["default"],
                      {"query": features.global_descriptors()})
    by_frames = {tuple(p.frames): p for p in proposals}
    assert set(by_frames) == {(0, 4), (1,), (2,)}
    assert by_frames[(0, 4)].confirmed and not by_frames[(0, 4)].single_view
    assert by_frames[(2,)].single_view and not by_frames[(1,)].single_view
    without = group(dict(conf, link_views=0), found, maps, frames, {"query": features}, propagate_confs["default"],
                    {"query": features.global_descriptors()})
    assert {tuple(p.frames) for p in without} == {(0,), (1,), (2,), (4,)}  # neighbours only: never linked


def test_a_tracked_single_view_is_kept_and_flagged_and_one_another_view_shows_is_rejected(tmp_path):
    maps, frames = _maps_and_frames()  # 3 keyframes: 2 sightings needed
    box = Candidate("appeared", "query", 0, (0.0, 0.0, 1.0, 1.0), 0.01, 0.95)
    source = ProposalSource(confs["vscdnet"], {}, Prompts(), "bundled", {}, {}, tmp_path)
    once, seen_elsewhere = (Proposal("appeared", "query", [0], box, 0.95, oid, single_view=single)
                            for oid, single in ((128, True), (129, False)))
    source.proposals = [once, seen_elsewhere]
    tracks = [_track(128, {0: slice(10, 40)}), _track(129, {0: slice(50, 60)})]  # both on the changed half
    kept = source._merged(tracks, {128: once, 129: seen_elsewhere}, {"query": frames}, maps)
    assert [t.id for t in kept] == [128] and kept[0].single_view and kept[0].record()["single_view"]
    assert once.status is Status.SINGLE_VIEW and once.confirmed and once.record()["single_view"] is True
    assert seen_elsewhere.status is Status.FEW_KEYFRAMES and not seen_elsewhere.confirmed


def test_a_single_sighting_is_confirmed_by_the_proposing_model_s_own_bar():
    """An object seen once at mean probability 0.89: under the default bar (0.9) it is rejected; with a model whose
    model.json carries a calibrated bar of 0.88 (``annotate train calibrate``) it is confirmed, and one seen at 0.87
    is still rejected, the reason naming that bar."""
    box = (100.0, 80.0, 160.0, 140.0)
    found = [Candidate("appeared", "query", 2, box, 0.02, 0.89), Candidate("appeared", "query", 3, box, 0.02, 0.87)]
    frames = {"query": FrameSet("query", Path("unused"), "photos", list(range(6)), (320, 240), (320, 240), None, 6)}
    features = _SweepFeatures()
    decided = {}
    for bar in (None, 0.88):
        maps = ChangeMaps(0.5, {"appeared": list(range(6))}, {}, bar)
        proposals = group(confs["vscdnet"], found, maps, frames, {"query": features}, propagate_confs["default"],
                          {"query": features.global_descriptors()})
        decided[bar] = {p.frames[0]: p for p in proposals}
    assert not decided[None][2].confirmed and not decided[None][3].confirmed
    assert decided[0.88][2].confirmed
    assert not decided[0.88][3].confirmed and "0.870 < 0.88" in decided[0.88][3].note
