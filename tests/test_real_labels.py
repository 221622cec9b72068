"""``annotate eval labels --real`` and ``--no-change``: the labels on real layouts, scored against their masks."""

import json
from pathlib import Path

import cv2
import numpy as np

from annotator.cli import main as cli
from annotator.io.labels import LabelSet
from annotator.io.recording import open_recording

EXAMPLE = Path(__file__).parent.parent / "examples" / "pair_0000"
FRAMES = [10, 22, 50]  # frame 22 shows both appeared objects of the example


def _obchange_layout(root: Path) -> str:
    """The real data's layout (obchange/<room>/sceneK/frame_II.jpg, obchange_masks/objects.json) made from the
    example: scene1 = reference frames, scene2 = query frames, the largest appeared object on them masked on its
    frame (its exact mask). Returns the object's name."""
    for scene, rec in (("scene1", "reference"), ("scene2", "query")):
        folder = root / "obchange" / "Room" / scene
        folder.mkdir(parents=True)
        for k, (_, frame) in enumerate(open_recording(EXAMPLE / f"{rec}.mp4").frames(FRAMES)):
            cv2.imwrite(str(folder / f"frame_{k:02d}.jpg"), frame[..., ::-1])
    meta = json.loads((EXAMPLE / "meta.json").read_text())
    appeared = [o["id"] for o in meta["objects"] if o["change"] == "appeared"]
    gt = LabelSet.open(EXAMPLE / "gt")
    area, k, oid = max(((gt.instances(f) == i).sum(), k, i) for k, f in enumerate(FRAMES) for i in appeared)
    assert area > 400  # the largest appeared object on the chosen frames
    mask = gt.instances(FRAMES[k]) == oid
    (root / "obchange_masks").mkdir()
    cv2.imwrite(str(root / "obchange_masks" / "m.png"), mask.astype(np.uint8) * 255)
    ys, xs = np.nonzero(mask)
    objects = [{"room": "Room", "scene": "scene2", "frame": f"frame_{k:02d}.jpg", "object": f"object {oid}",
                "box_xyxy": [int(xs.min()), int(ys.min()), int(xs.max() + 1), int(ys.max() + 1)], "mask": "m.png"}]
    (root / "obchange_masks" / "objects.json").write_text(json.dumps({"objects": objects}))
    return f"object {oid}"


def test_real_revisits_are_labelled_and_their_masked_frames_scored(tmp_path, capsys):
    name = _obchange_layout(tmp_path / "real")
    assert cli(["-q", "eval", "labels", "--real", str(tmp_path / "real"), "--mode", "oracle", "--warp", "homography",
                "--work", str(tmp_path / "work"), "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    (visit,) = result["visits"]
    assert visit["visit"] == "Room scene1 -> scene2" and visit["objects"] == 1 and visit["frames"] == 1
    assert visit["object_recall"] == 1.0 and visit["object_iou"][name] > 0.7 and visit["f1"] > 0.7  # one box: found
    assert result["overall"]["objects"] == 1


def test_real_revisits_are_labelled_with_the_segmenter_given(tmp_path, capsys):
    """``--segmenter`` reaches the real runs (a tiny SAM export's blob masks, not the bundled model's), and a
    segmenter that is not there is refused before any work."""
    import tiny_onnx

    name = _obchange_layout(tmp_path / "real")
    args = ["-q", "eval", "labels", "--real", str(tmp_path / "real"), "--mode", "oracle", "--warp", "homography",
            "--json"]
    assert cli(args + ["--segmenter", str(tmp_path / "none"), "--work", str(tmp_path / "refused")]) == 2
    assert "no such segmenter" in capsys.readouterr().err and not (tmp_path / "refused").exists()
    runs = {}
    for segmenter in ("bundled", str(tiny_onnx.sam1(tmp_path / "sam1"))):
        assert cli(args + ["--segmenter", segmenter, "--work", str(tmp_path / Path(segmenter).name)]) == 0
        runs[segmenter] = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["visits"][0]["object_iou"][name]
    bundled, tiny = runs.values()
    assert bundled > 0.7 and abs(tiny - bundled) > 0.05


def test_no_change_photo_sets_count_the_query_frames_labelled(tmp_path, capsys):
    scene = tmp_path / "sets" / "scene_0000"
    scene.mkdir(parents=True)
    for k, (_, frame) in enumerate(open_recording(EXAMPLE / "reference.mp4").frames([5, 15, 25, 35, 45])):
        cv2.imwrite(str(scene / f"{k:04d}_rgb.jpg"), frame[..., ::-1])
    assert cli(["-q", "eval", "labels", "--no-change", str(tmp_path / "sets"), "--warp", "homography",
                "--work", str(tmp_path / "work")]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    result = json.loads(out[-1])
    (row,) = result["sets"]
    assert row["scene"] == "scene_0000" and row["frames"] == 3  # photos 0, 2, 4 as the query
    assert out[0] == f"scene_0000: {row['frames_with_change']} of 3 query frames labelled with change"
    assert result["overall"]["frames_with_change"] == row["frames_with_change"]
