"""annotate pair: prompts, propagation, the warp-and-segment union, COCO-RLE and the Rerun review."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from annotator.cli import main as cli
from annotator.errors import InputError
from annotator.eval import labels as eval_labels
from annotator.io.atomic import write_json
from annotator.io.labels import LabelSet
from annotator.io.pairs import read_meta
from annotator.label import coco, prompts
from annotator.label.tracks import BoxedMasks, ObjectTrack
from annotator.label.union import agreeing_warps, confs as union_confs, consensus, pick_sources
from annotator.warps.auto import ObjectWarp

EXAMPLE = Path(__file__).parent.parent / "examples" / "pair_0000"
GIVEN = {"query": (66, (320, 240)), "auxiliary": (69, (320, 240)), "reference": (65, (320, 240))}


def _write(tmp_path, data) -> Path:
    path = tmp_path / "prompts.json"
    path.write_text(json.dumps(data) if not isinstance(data, str) else data)
    return path


@pytest.mark.parametrize("data,message", [
    ("{not json", "not a readable JSON"),
    ({"objects": [{"id": 1, "kind": "moved", "prompts": [{"frame": 0, "box": [0, 0, 5, 5]}]}]}, "object 1: kind"),
    ({"objects": [{"id": 1, "kind": "appeared", "prompts": [{"frame": 66, "box": [0, 0, 5, 5]}]}]},
     "object 1 prompt 0: frame 66 is not a frame"),
    ({"objects": [{"id": 2, "kind": "appeared", "prompts": [{"frame": 3, "points": [[400, 10]]}]}]},
     r"object 2 prompt 0: point \(400, 10\) is off"),
    ({"objects": [{"id": 2, "kind": "appeared", "prompts": [{"frame": 3, "box": [10, 10, 5, 20]}]}]}, "box"),
    ({"objects": [{"id": 3, "kind": "appeared", "recording": "auxiliary", "prompts": [{"frame": 1,
                                                                                       "box": [0, 0, 5, 5]}]}]},
     "prompted in query"),
    ({"objects": [{"id": 4, "kind": "appeared", "prompts": [{"frame": 1, "box": [0, 0, 5, 5]}]},
                  {"id": 4, "kind": "appeared", "prompts": [{"frame": 2, "box": [0, 0, 5, 5]}]}]}, "id given twice"),
    ({"objects": [{"id": 5, "kind": "appeared", "prompts": [{"frame": 1, "points": [[3, 3]], "labels": [0]}]}]},
     "positive point"),
    ({"objects": [], "no_change_frames": [70]}, "no_change_frames"),
    ({"objects": [], "keep": [130, "131"]}, "'keep' must be a list of integers"),
    ({"objects": [], "remove": [130], "keep": [130, 131]}, r"\[130\] are both in 'remove' and in 'keep'"),
])
def test_a_malformed_prompts_file_names_the_entry(tmp_path, data, message):
    with pytest.raises(InputError, match=message):
        prompts.load(_write(tmp_path, data), GIVEN)


def test_prompts_round_trip(tmp_path):
    data = {"objects": [{"id": 7, "kind": "disappeared", "recording": "reference", "label": "mug",
                         "prompts": [{"frame": 5, "box": [1, 2, 30, 40], "points": [[10, 10], [3, 4]],
                                      "labels": [1, 0]},
                                     {"frame": 2, "points": [[5, 6]]}]}],
            "remove": [9], "keep": [130], "no_change_frames": [3]}
    loaded = prompts.load(_write(tmp_path, data), GIVEN)
    assert [p.frame for p in loaded.objects[0].prompts] == [2, 5]  # sorted by frame
    again = prompts.load(_write(tmp_path, prompts.dump(loaded)), GIVEN)
    assert again == loaded and again.remove == {9} and again.keep == {130} and again.no_change_frames == {3}


def test_consensus_keeps_what_a_majority_of_warps_agree_on():
    a, b, c = (np.zeros((4, 6), bool) for _ in range(3))
    a[:, :3], b[:, 1:4], c[:, 5] = True, True, True
    two, agreement = consensus([a, b])
    assert (two == (a & b)).all() and agreement == pytest.approx(0.5)
    three, _ = consensus([a, b, c])
    assert (three == (a & b)).all()  # two of three
    one, agreement = consensus([c])
    assert (one == c).all() and agreement == 1.0


def _square(x: int) -> np.ndarray:
    mask = np.zeros((40, 60), bool)
    mask[10:30, x:x + 20] = True
    return mask


def test_disagreeing_warps_give_way_to_the_mode_whose_warps_agree():
    """Three sources of one object: auto's plane warps land on three places (a plane fitted across a box's
    faces), the local homographies on one: those are taken. Not where auto's warps agree, not for a mode that
    agrees no better, and never the visual hull (the same mask for every source, whatever it is worth)."""
    conf = union_confs["default"]

    def every(plane_x, local_x, hull_x=5):
        return [{"colmap-plane": ObjectWarp("colmap-plane", _square(p), True, "plane"),
                 "homography-local": ObjectWarp("homography-local", _square(x), True, "local"),
                 "colmap-hull": ObjectWarp("colmap-hull", _square(hull_x), True, "hull")}
                for p, x in zip(plane_x, local_x)]

    def auto_of(warps):
        return [ObjectWarp("auto", w["colmap-plane"].mask, True, "colmap-plane: views 6° apart; plane") for w in warps]

    scattered = every((0, 14, 28), (20, 21, 22))
    picked = agreeing_warps(conf, auto_of(scattered), scattered)
    assert [w.reason.split(":")[0] for w in picked] == ["homography-local"] * 3
    assert all(np.array_equal(w.mask, s["homography-local"].mask) for w, s in zip(picked, scattered))
    for case, warps in (("auto's own warps agree", every((20, 21, 22), (0, 14, 28))),
                        ("nothing agrees better; the hull is never taken", every((0, 14, 28), (2, 16, 30)))):
        chosen = auto_of(warps)
        assert agreeing_warps(conf, chosen, warps) is chosen, case
    chosen = auto_of(scattered)
    assert agreeing_warps(dict(conf, warp="homography"), chosen, scattered) is chosen


def test_warp_sources_are_the_best_matched_frames_with_whole_masks_first():
    conf = dict(union_confs["default"], sources=3)
    cut, whole, tiny = np.zeros((40, 60), bool), _square(20), np.zeros((40, 60), bool)
    cut[25:40, 10:30] = True  # runs off the bottom of its frame
    tiny[5:8, 5:8] = True  # 9 px < min_pixels
    masks = {1: cut, 2: whole, 3: tiny, 4: cut, 5: whole, 6: whole}
    assert pick_sources(conf, [1, 2, 3, 4, 5, 6, 7], masks) == [2, 5, 6]
    assert pick_sources(conf, [4, 1, 2, 3], masks) == [2, 4, 1]  # cut ones where there are no more whole ones
    assert pick_sources(conf, [3, 7], masks) == []


def test_coco_rle_round_trips_non_square_masks():
    rng = np.random.default_rng(0)
    mask = rng.random((7, 11)) > 0.5
    code = coco.encode(mask)
    assert code["size"] == [7, 11] and isinstance(code["counts"], str)
    assert np.array_equal(coco.decode(code), mask)  # shape and orientation kept (RLE is column-major)


def test_a_label_comes_back_from_its_coco_instances():
    ids = np.zeros((30, 50), np.uint8)
    ids[2:9, 40:50] = 3  # at the right border
    ids[10:30, 0:20] = 7  # at the bottom-left corner
    ids[12:14, 30:31] = 9  # one column
    objects = coco.instances(ids)
    assert sorted(objects) == [3, 7, 9] and objects[3]["bbox"] == [40, 2, 10, 7] and objects[9]["area"] == 2
    assert np.array_equal(coco.ids_of(objects, (50, 30)), ids)
    assert coco.ids_of(coco.instances(np.zeros((30, 50), np.uint8)), (50, 30)).shape == (30, 50)


def test_a_track_gives_back_each_mask_it_was_given_and_keeps_only_its_box():
    rng = np.random.default_rng(1)
    masks = {0: np.zeros((48, 64), bool), 1: np.ones((48, 64), bool), 2: np.zeros((48, 64), bool)}
    masks[2][40:48, 3:9] = rng.random((8, 6)) > 0.3  # a ragged blob at the bottom border
    masks[2][40, 3] = masks[2][47, 8] = True  # its box's corners
    track = ObjectTrack(1, "appeared", "query", dict(masks))
    assert isinstance(track.masks, BoxedMasks) and sorted(track.masks) == [0, 1, 2] and 3 not in track.masks
    for f, mask in masks.items():
        back = track.masks[f]
        assert back.dtype == bool and np.array_equal(back, mask)
    track.masks[2][:] = True  # a copy: the track is not changed through it
    assert np.array_equal(track.masks[2], masks[2])
    assert track.masks._parts[2][3].size == 8 * 6 and track.masks._parts[0][3].size == 0
    del track.masks[1]
    assert sorted(track.masks) == [0, 2]


def _logged_outlines(rrd: Path, wanted, shape: tuple[int, int]) -> dict[str, dict[int, np.ndarray]]:
    """Entity -> frame -> the mask the outlines logged there give back (LineStrips2D through its border pixels'
    centres, holes' borders too, filled together as OpenCV does)."""
    from rerun.chunk import RrdReader

    out = {}
    for chunk in RrdReader(rrd).stream():
        if not wanted(chunk.entity_path):
            continue
        batch = chunk.to_record_batch()
        for frame, strips in zip(batch.column("frame").to_pylist(), batch.column("LineStrips2D:strips").to_pylist()):
            region = np.zeros(shape, np.uint8)
            polygons = [np.round(np.array(s)[:-1] - 0.5).astype(np.int32)[:, None] for s in strips]
            out.setdefault(chunk.entity_path, {})[frame] = cv2.drawContours(region, polygons, -1, 1, cv2.FILLED) > 0
    return out


def _logged_labels(rrd: Path) -> dict[int, np.ndarray]:
    from rerun.chunk import RrdReader

    out = {}
    for chunk in RrdReader(rrd).stream():
        if chunk.entity_path != "/query/label":
            continue
        batch = chunk.to_record_batch()
        for frame, buf, fmt in zip(batch.column("frame").to_pylist(), batch.column("SegmentationImage:buffer"),
                                   batch.column("SegmentationImage:format").to_pylist()):
            w, h = fmt[0]["width"], fmt[0]["height"]
            out[frame] = np.asarray(buf[0].values.to_numpy(zero_copy_only=False)).reshape(h, w)
    return out


def _entities(rrd: Path) -> set[str]:
    from rerun.chunk import RrdReader

    return {chunk.entity_path for chunk in RrdReader(rrd).stream()}


def test_annotate_pair_end_to_end_on_the_example(tmp_path, capsys):
    """Oracle prompts (one box per changed object, on its largest frame): labels close to the
    exact ground truth, COCO-RLE equal to the instance PNGs, a review that logs exactly the
    written labels, and a rerun after editing one object's prompt recomputes only that object."""
    meta = read_meta(EXAMPLE)
    oracle = eval_labels.oracle_prompts(EXAMPLE, meta)
    prompts_path = tmp_path / "prompts.json"
    write_json(prompts_path, prompts.dump(oracle))
    out = tmp_path / "run"
    args = ["-q", "pair", "--query", str(EXAMPLE / "query.mp4"), "--aux", str(EXAMPLE / "auxiliary.mp4"),
            "--ref", str(EXAMPLE / "reference.mp4"), "--prompts", str(prompts_path), "--out", str(out),
            "--warp", "homography", "--no-proposals"]
    assert cli(args) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["objects"] == len(oracle.objects) and summary["frames"] == 66
    assert sorted(summary["recomputed_objects"]) == sorted(o.id for o in oracle.objects)
    labels = LabelSet.open(out / "labels")
    index = json.loads((out / "labels" / "labels.json").read_text())
    assert index["mask_source"] == "prompt" and all(o["source"] == "prompt" for o in index["objects"].values())
    carried = {int(k): o.get("frames_carried", 0) for k, o in index["objects"].items()}
    assert any(carried.values()) and carried == {int(k): o["carried"] for k, o in summary["per_object"].items()}
    result = eval_labels.score_pair(EXAMPLE, out / "labels", [])
    assert result["f1"] >= 0.9 and result["object_recall"] == 1.0

    coco_json = json.loads((out / "labels" / "coco.json").read_text())
    assert {c["name"] for c in coco_json["categories"]} == {"appeared", "disappeared"}
    for ann in coco_json["annotations"]:
        mask = coco.decode(ann["segmentation"])
        assert np.array_equal(mask, labels.instances(ann["image_id"]) == ann["object_id"])
        kind = labels.objects[ann["object_id"]]["kind"]
        assert coco.CATEGORY[kind] == ann["category_id"]

    logged = _logged_labels(out / "review.rrd")
    assert sorted(logged) == labels.frames
    for f in labels.frames:
        assert np.array_equal(logged[f], labels.instances(f))
    entities = _entities(out / "review.rrd")
    assert "/reference/image" not in entities  # no object prompted in the reference: it is not matched
    for entity in ("/query/image", "/query/boxes", "/auxiliary/image", "/auxiliary/masks",
                   "/metrics/per_frame/auxiliary_match_confidence", "/metrics/per_frame/flags",
                   "/metrics/per_frame/label_area", "/metrics/inliers/auxiliary"):
        assert entity in entities
    warps = {}  # (frame, object) -> the warps of a disappeared object the review outlined, before the vote
    shape = next(iter(logged.values())).shape
    for entity, regions in _logged_outlines(out / "review.rrd", lambda e: e.startswith("/query/warped/"),
                                            shape).items():
        oid = int(entity.split("/")[3])
        for f, region in regions.items():
            warps.setdefault((f, oid), []).append(region)
    assert warps
    for (f, oid), regions in warps.items():  # the label holds the strict majority of exactly these warps
        majority = np.sum(regions, axis=0) * 2 > len(regions)
        label = labels.instances(f)
        if label.shape != majority.shape:
            label = cv2.resize(label, majority.shape[::-1], interpolation=cv2.INTER_NEAREST)
        taken = (label != 0) & (label != oid)  # an object earlier in the tracks' order keeps its pixels
        assert np.array_equal(majority & ~taken, label == oid)

    edited = prompts.dump(oracle)
    changed = edited["objects"][0]
    box = changed["prompts"][0]["box"]
    changed["prompts"][0]["box"] = [box[0], box[1], box[2] - 1, box[3]]
    write_json(prompts_path, edited)
    assert cli(args) == 0
    again = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert again["recomputed_objects"] == [changed["id"]]


def test_bad_prompts_stop_annotate_pair_before_the_labels(tmp_path, capsys):
    bad = _write(tmp_path, {"objects": [{"id": 1, "kind": "appeared", "prompts": [{"frame": 500,
                                                                                   "box": [0, 0, 4, 4]}]}]})
    out = tmp_path / "run"
    assert cli(["-q", "pair", "--query", str(EXAMPLE / "query.mp4"), "--aux", str(EXAMPLE / "auxiliary.mp4"),
                "--prompts", str(bad), "--out", str(out), "--warp", "homography"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "object 1 prompt 0: frame 500" in err
    assert not out.exists()  # refused before any work


def test_labels_export_to_the_papers_layout(tmp_path):
    from annotator.synth import export

    labels_dir = tmp_path / "run" / "labels"
    labels_dir.mkdir(parents=True)
    gt = LabelSet.open(EXAMPLE / "gt")
    index = json.loads((EXAMPLE / "gt" / "labels.json").read_text())
    index.update(reference=str(EXAMPLE / "reference.mp4"), query=str(EXAMPLE / "query.mp4"))
    (labels_dir / "labels.json").write_text(json.dumps(index))
    for sub in ("masks", "instances"):
        (labels_dir / sub).symlink_to(EXAMPLE / "gt" / sub)
    (space,) = export.main([export.labelled_space(labels_dir, roots=[EXAMPLE])], tmp_path / "root", progress=False)
    assert space == tmp_path / "root" / "test" / "run"
    assert len(list((space / "scene0_frames").glob("*.jpg"))) == 65
    assert len(list((space / "scene1_frames").glob("*.jpg"))) == 66
    import cv2

    for f in gt.frames[::10]:
        name = f"change_mask_scene0_to_scene1_{f:04d}.png"
        mask = cv2.imread(str(space / "change_mask_scene0_to_scene1_frames" / name), cv2.IMREAD_GRAYSCALE)
        assert np.array_equal(mask > 0, gt.mask(f))
    del index["reference"]
    (labels_dir / "labels.json").write_text(json.dumps(index))
    with pytest.raises(InputError, match="no reference recording"):
        export.labelled_space(labels_dir)


def test_the_appearance_guard_tells_another_object():
    import cv2

    from annotator.label.propagate import appearance

    rng = np.random.default_rng(1)
    red = np.zeros((40, 40, 3), np.uint8)
    red[..., 0] = 200 + rng.integers(0, 30, (40, 40))
    blue = red[..., ::-1].copy()
    mask = np.ones((40, 40), bool)
    same = cv2.compareHist(appearance(red, mask), appearance(red[::-1], mask), cv2.HISTCMP_BHATTACHARYYA)
    other = cv2.compareHist(appearance(red, mask), appearance(blue, mask), cv2.HISTCMP_BHATTACHARYYA)
    assert same < 0.2 and other > 0.65  # the default stop is 0.65


def test_the_pipelines_union_conf_reaches_the_disappeared_objects_warps(tmp_path, monkeypatch):
    """Every setting of a stage comes through the pipeline's conf: the 3-D warp settings of a union conf named
    there are the ones the union's warps read (not the module's defaults)."""
    from annotator.eval.labels import write_oracle_prompts
    from annotator.synth import generate
    from annotator.label import union
    from annotator.warps import auto, colmap
    from pipelines.pair import pipeline

    (pair,) = generate.main(generate.make_conf("default", frames=[8, 10], size=[96, 72], changes=[2, 2]),
                            tmp_path / "data", pairs=1, seed=13, progress=False)
    write_oracle_prompts(pair)
    assert "disappeared" in {o["kind"] for o in json.loads((pair / "prompts.json").read_text())["objects"]}
    seen, real = [], auto.object_warps
    monkeypatch.setattr(auto, "object_warps", lambda conf, *a: (seen.append(conf), real(conf, *a))[1])
    probe = dict(colmap.confs["default"], hull_frames=5)
    monkeypatch.setitem(union.confs, "probe", dict(union.confs["default"], colmap=probe, warp="homography"))
    inputs = pipeline.Inputs.for_generated_pair(pair, prompts=pair / "prompts.json", proposals=False)
    pipeline.main(dict(pipeline.confs["default"], union="probe"), inputs, tmp_path / "run", progress=False)
    assert seen and all(c is probe for c in seen)
    assert not (tmp_path / "run" / "work" / "colmap").exists()  # the union conf's warp: no reconstruction made
