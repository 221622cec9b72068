"""Generator outputs: layout, determinism, caching, presets, export, command line."""

import json

import cv2
import numpy as np
import pytest

from annotator.cli import main as cli
from annotator.io.labels import LabelSet
from annotator.io.recording import open_recording
from annotator.synth import export, generate
from conftest import load_meta


def test_pair_folder_layout(video_pair):
    meta = load_meta(video_pair)
    for rec in ("reference", "query", "auxiliary"):
        r = open_recording(video_pair / meta["recordings"][rec]["path"])
        assert r.num_frames == meta["recordings"][rec]["frames"] and r.size == (320, 240)
        assert r.fps == pytest.approx(meta["conf"]["fps"])
        assert len(list((video_pair / "gt" / "depth" / rec).glob("*.png"))) == r.num_frames
    labels = LabelSet.open(video_pair / "gt")
    assert labels.frames == list(range(meta["recordings"]["query"]["frames"]))
    cams = json.loads((video_pair / "gt" / "cameras.json").read_text())
    assert np.array(cams["query"]).shape == (meta["recordings"]["query"]["frames"], 4, 4)
    assert meta["changes"]["total"] == len(labels.objects)
    assert 3 <= meta["changes"]["total"] <= 10
    inst = np.asarray(__import__("PIL.Image", fromlist=["Image"]).open(video_pair / "gt" / "instances" / "000000.png"))
    assert __import__("PIL.Image", fromlist=["Image"]).open(video_pair / "gt" / "instances" / "000000.png").mode == "P"
    assert set(np.unique(inst)) <= {0, *labels.objects}


def test_same_seed_same_pair_and_rerun_reuses(tmp_path, clean_pair):
    meta = load_meta(clean_pair)
    (again,) = generate.main(meta["conf"], tmp_path, pairs=1, seed=meta["seed"], progress=False)
    for rel in ("meta.json", "gt/labels.json", "gt/cameras.json", "query/000005.png", "gt/masks/000004.png",
                "gt/depth/auxiliary/000003.png"):
        assert (again / rel).read_bytes() == (clean_pair / rel).read_bytes(), rel
    stamp = (again / "meta.json").stat().st_mtime_ns
    generate.main(meta["conf"], tmp_path, pairs=1, seed=meta["seed"], progress=False)
    assert (again / "meta.json").stat().st_mtime_ns == stamp  # reused, not regenerated
    (other,) = generate.main(meta["conf"], tmp_path / "s", pairs=1, seed=meta["seed"] + 1, progress=False)
    assert (other / "meta.json").read_bytes() != (again / "meta.json").read_bytes()


def test_pair_index_does_not_depend_on_pair_count(tmp_path):
    conf = generate.make_conf("default", frames=[3, 4])
    a = generate.main(conf, tmp_path / "a", pairs=2, seed=1, progress=False)[1]
    meta_b = generate.build_scene(conf, seed=1, index=1)
    assert load_meta(a)["room_size"] == meta_b.room.size.round(4).tolist()


def test_progress_goes_to_stderr_and_stdout_holds_the_result(tmp_path, capsys):
    assert cli(["synth", "--out", str(tmp_path), "--frames", "3-4", "--size", "64x48", "--changes", "1"]) == 0
    out, err = capsys.readouterr()
    assert out.strip() == f"1 pair(s) in {tmp_path}"  # what `--json` commands that generate pairs rely on
    assert "pair_0000: 1 changes" in err


def test_hard_preset_nuisances_change_pixels_not_labels(tmp_path):
    """Lighting change, blur, noise and compression alter the images; the labels of the same
    scene stay exactly the same."""
    base = generate.make_conf("hard", frames=[6, 6], format="frames")
    clean = dict(base, lighting_change=0.0, noise_std=0.0, motion_blur=0.0, jpeg_quality=0)
    (hard,) = generate.main(base, tmp_path / "hard", pairs=1, seed=2, progress=False)
    (plain,) = generate.main(clean, tmp_path / "plain", pairs=1, seed=2, progress=False)
    m = load_meta(hard)
    assert m["size"] == [640, 480] and 15 <= m["changes"]["total"] <= 25
    assert m["recordings"]["query"]["lighting"] != m["recordings"]["reference"]["lighting"]
    for f in range(6):
        assert (hard / f"gt/masks/{f:06d}.png").read_bytes() == (plain / f"gt/masks/{f:06d}.png").read_bytes()
    a = cv2.imread(str(hard / "query" / "000003.png")).astype(float)
    b = cv2.imread(str(plain / "query" / "000003.png")).astype(float)
    assert np.abs(a - b).mean() > 3


def test_export_to_the_papers_layout(tmp_path, video_pair):
    meta = load_meta(video_pair)
    (space,) = export.main(export.generated_spaces(video_pair), tmp_path / "root", split="test", progress=False)
    assert space == tmp_path / "root" / "test" / video_pair.name
    nq = meta["recordings"]["query"]["frames"]
    ref = sorted((space / "scene0_frames").iterdir())
    qry = sorted((space / "scene1_frames").iterdir())
    masks = sorted((space / "change_mask_scene0_to_scene1_frames").iterdir())
    assert len(ref) == meta["recordings"]["reference"]["frames"] and len(qry) == nq == len(masks)
    assert qry[0].name == "scene1_0000.jpg" and masks[-1].name == f"change_mask_scene0_to_scene1_{nq - 1:04d}.png"
    labels = LabelSet.open(video_pair / "gt")
    for f in (0, nq - 1):
        m = cv2.imread(str(masks[f]), cv2.IMREAD_GRAYSCALE)
        assert np.array_equal(m > 0, labels.mask(f))


def test_cli_lists_subcommands_and_generates(tmp_path, capsys):
    with pytest.raises(SystemExit):
        cli(["--help"])
    help_text = capsys.readouterr().out
    for sub in ("synth", "ingest", "export-paper", "bench"):
        assert sub in help_text
    assert cli(["-q", "synth", "--out", str(tmp_path), "--frames", "3-4", "--changes", "2-3", "--format",
                "frames"]) == 0
    meta = load_meta(tmp_path / "pair_0000")
    assert meta["conf"]["frames"] == [3, 4] and 2 <= meta["changes"]["total"] <= 3
    assert cli(["-q", "export-paper", "--data", str(tmp_path / "nothing"), "--out", str(tmp_path / "x")]) == 2


def test_committed_example_is_what_make_example_produces(tmp_path):
    """examples/pair_0000 was made by `annotate synth --seed 7 --frames 60-70`: regenerate it."""
    from pathlib import Path

    example = Path(__file__).parent.parent / "examples" / "pair_0000"
    meta = load_meta(example)
    assert meta["seed"] == 7 and meta["conf"]["frames"] == [60, 70]
    (again,) = generate.main(meta["conf"], tmp_path, pairs=1, seed=7, progress=False)
    assert (again / "meta.json").read_bytes() == (example / "meta.json").read_bytes()
    assert (again / "gt" / "labels.json").read_bytes() == (example / "gt" / "labels.json").read_bytes()
    for f in (0, 33, meta["recordings"]["query"]["frames"] - 1):
        name = f"{f:06d}.png"
        assert (again / "gt" / "masks" / name).read_bytes() == (example / "gt" / "masks" / name).read_bytes()


def test_one_held_out_rule_for_both_models():
    """A pair is (seed, index): the segmenter's seed ranges and VSCDNet's seeded splits are
    checked by the same intersection."""
    from annotator.errors import InputError
    from annotator.synth import splits

    segmenter = {"train_seeds": [100, 160], "val_seeds": [200, 206]}
    vscd = {"splits": {"val-default": {"seed": 300, "preset": "default", "pairs": 4}}}
    splits.check_held_out(splits.PairSet("eval", 160, 6, one_per_seed=True), segmenter)  # just after the range
    with pytest.raises(InputError, match="train seeds split"):
        splits.check_held_out(splits.PairSet("eval", 155, 6, one_per_seed=True), segmenter)
    splits.check_held_out(splits.PairSet("eval", 301, 6), vscd)  # another seed: other pairs
    with pytest.raises(InputError, match="val-default split"):
        splits.check_held_out(splits.PairSet("eval", 300, 1), vscd)
    with pytest.raises(InputError):  # (300, 0) is pair 0 of seed 300 under either layout
        splits.check_held_out(splits.PairSet("eval", 298, 3, one_per_seed=True), vscd)
