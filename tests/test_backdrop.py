"""Generated pairs on a real RGB-D sweep (``annotate synth --backdrop``): the labels follow the generator's
definition, the sensor depth hides what is behind the scene, the recordings are stretches of the sweep that
keep the held-out part out of training, and VSCDNet's training takes the pairs and the no-change sets."""

import json

import cv2
import numpy as np
import onnx
import pytest
from onnx import numpy_helper

from annotator.cli import build_parser, main as cli
from annotator.cli.data import synth_conf
from annotator.errors import InputError
from annotator.geometry import PinholeCamera, project
from annotator.io.labels import LabelSet
from annotator.io.recording import open_recording
from annotator.synth import backdrop, generate
from real_layouts import make_real_train, make_sweep
from vscd_model import data, train

SIZE = (160, 120)


@pytest.fixture(scope="module")
def real(tmp_path_factory):
    """A real_train-like folder: the sweep as redkitchen/, COCO and DAVIS photos, no-change photo sets."""
    root = make_real_train(tmp_path_factory.mktemp("backdrop") / "real_train")
    make_sweep(root / "redkitchen", frames=80, size=SIZE)
    rng = np.random.default_rng(0)
    for s in range(data.NOCHANGE_TRAIN_SCENES + 1):
        scene = root / "hope_nochange" / f"scene_{s:04d}"
        scene.mkdir(parents=True)
        base = rng.integers(0, 256, (9, 12, 3)).astype(np.uint8)
        for j in range(3):  # one scene under three lightings
            photo = cv2.resize(np.clip(base * (0.7 + 0.3 * j), 0, 255).astype(np.uint8), SIZE)
            cv2.imwrite(str(scene / f"{j:04d}_rgb.jpg"), photo)
    return root


@pytest.fixture(scope="module")
def pair(real, tmp_path_factory):
    conf = generate.make_conf(backdrop=real / "redkitchen", cutouts=real, size=list(SIZE), frames=[4, 5],
                              changes=[3, 3], objects=[5, 5], noise_std=0.0, lighting_change=0.0,
                              format="frames")  # lossless: the pixel checks below see what was drawn
    (pair,) = generate.main(conf, tmp_path_factory.mktemp("pairs"), pairs=1, seed=2, progress=False)
    return pair


def _frames(pair, rec):
    return [f for _, f in open_recording(pair / rec).frames()]


def test_labels_are_the_changed_objects_of_the_all_objects_state(pair, real):
    """The cut-outs are blue on a grey floor: a query pixel labelled as an appeared object is drawn (blue) in the
    query, one labelled as a disappeared object is the bare floor there, and every label pixel lies inside the
    projection of its object's 3-D box (with the query camera of cameras.json)."""
    meta = json.loads((pair / "meta.json").read_text())
    kinds = {o["id"]: o["change"] for o in meta["objects"] if o["change"]}
    assert sorted(set(kinds.values())) == ["appeared", "disappeared"]
    sweep = backdrop.read_sweep(real / "redkitchen")
    cams = json.loads((pair / "gt" / "cameras.json").read_text())
    camera = PinholeCamera.from_dict(cams["camera"])
    labels = LabelSet.open(pair / "gt")
    seen = {"appeared": 0, "disappeared": 0}
    for k, (frame, i) in enumerate(zip(_frames(pair, "query"), meta["recordings"]["query"]["sweep_frames"])):
        bare = sweep.rgb(i, SIZE).astype(int)
        blue = (frame[..., 2].astype(int) - frame[..., 0] > 60)
        assert not (bare[..., 2] - bare[..., 0] > 60).any()
        ids = np.asarray(labels.instances(k))
        assert np.array_equal(labels.mask(k), ids > 0)
        for oid, kind in kinds.items():
            px = ids == oid
            if not px.any():
                continue
            inner = cv2.erode(px.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)  # off the soft edge
            if kind == "appeared":
                assert blue[inner].mean() > 0.95
            else:
                assert not blue[inner].any() and np.abs(frame[inner].astype(int) - bare[inner]).max() < 25
            seen[kind] += int(px.sum())
            obj = next(o for o in meta["objects"] if o["id"] == oid)
            corners = np.array(np.meshgrid(*zip(obj["box_min"], obj["box_max"]))).T.reshape(-1, 3)
            uv, _ = project(camera, np.array(cams["query"][k]), corners)
            ys, xs = np.nonzero(px)
            assert xs.min() >= uv[:, 0].min() - 1 and xs.max() <= uv[:, 0].max() + 1
            assert ys.min() >= uv[:, 1].min() - 1 and ys.max() <= uv[:, 1].max() + 1
    assert seen["appeared"] > 100 and seen["disappeared"] > 100
    # the reference shows the disappeared objects and none that appeared
    ref_ids = [cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in (pair / "gt" / "instance" / "reference").glob("*.png")]
    shown = set(np.unique(np.concatenate([r.ravel() for r in ref_ids]))) - {1000}
    assert {o for o, k in kinds.items() if k == "disappeared"} <= shown
    assert not {o for o, k in kinds.items() if k == "appeared"} & shown


def test_a_new_light_shades_the_query_by_its_surfaces_and_changes_no_label(pair, real, tmp_path):
    """--relight: the same pair (objects, stretches, labels, reference) with the query lit anew; the floor (z up)
    brightens or darkens by (1 - s) + 2 s max(0, up . l) for the light drawn; relight 0 hashes as pairs cached
    before the setting existed, so they stay valid."""
    meta = json.loads((pair / "meta.json").read_text())
    conf = dict(meta["conf"], relight=0.8)
    (relit,) = generate.main(conf, tmp_path / "pairs", pairs=1, seed=2, progress=False)
    new = json.loads((relit / "meta.json").read_text())
    assert new["objects"] == meta["objects"]
    assert all(np.array_equal(a, b) for a, b in zip(_frames(relit, "reference"), _frames(pair, "reference")))
    before, after = LabelSet.open(pair / "gt"), LabelSet.open(relit / "gt")
    assert all(np.array_equal(before.mask(f), after.mask(f)) for f in range(len(before.frames)))
    light = new["recordings"]["query"]["lighting"]
    s, towards = light["light_strength"], np.array(light["light_direction"])
    assert 0.4 <= s <= 0.8
    assert new["recordings"]["auxiliary"]["lighting"]["light_strength"] == pytest.approx(0.3 * s, abs=1e-4)
    floor_gain = (1 - s) + 2 * s * max(0.0, towards[2])
    for k, (a, b) in enumerate(zip(_frames(pair, "query"), _frames(relit, "query"))):
        floor = (cv2.imread(str(pair / "gt" / "instance" / "query" / f"{k:06d}.png"), cv2.IMREAD_UNCHANGED) == 1000)
        floor = cv2.erode(floor.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0  # off the objects' shading blur
        dark = floor & (a[..., 0] < 120)  # the checker's dark squares (90): lit by <= 1.8, never clipped
        assert dark.sum() > 200
        assert np.median(b[dark][:, 0] / a[dark][:, 0]) == pytest.approx(floor_gain, abs=0.03)
    assert generate._conf_hash(dict(meta["conf"], relight=0.0), 2, 0) == generate._conf_hash(meta["conf"], 2, 0)
    assert generate._conf_hash(conf, 2, 0) != generate._conf_hash(meta["conf"], 2, 0)


def test_the_sensor_depth_hides_what_is_behind_the_scene():
    """A cut-out 1.2 m ahead, the scene 2 m away but 0.5 m in the left half: it shows only in the right half,
    there exactly where it shows with nothing in front."""
    camera = PinholeCamera(100.0, 100.0, 79.5, 59.5, 160, 120)
    cut = backdrop.Cutout(np.full((40, 40, 3), 200, np.uint8), np.ones((40, 40), np.float32), "test")
    obj = backdrop.PlacedObject(1, cut, np.array([0.0, 0.3, 1.2]), np.array([1.0, 0, 0]), np.array([0, -1.0, 0]),
                                0.6, 0.6)
    scene = np.full((120, 160), 2.0, np.float32)
    scene[:, :80] = 0.5

    def shown(depth):
        inst = np.zeros(depth.shape, np.uint16)
        n = backdrop.draw(obj, camera, np.eye(4), np.zeros((120, 160, 3), np.uint8), depth,
                          np.full(depth.shape, np.inf, np.float32), inst)
        return n, inst == 1

    n, front = shown(scene)
    whole = shown(np.zeros_like(scene))[1]  # no depth known: nothing in front
    assert n == front.sum() > 0 and not front[:, :80].any()
    assert np.array_equal(front, whole & (np.arange(160) >= 80)[None])


def test_stretches_keep_the_held_out_windows_out_of_training(real):
    sweep = backdrop.read_sweep(real / "redkitchen")
    index, overlap = backdrop.sweep_overlap(str(sweep.root))
    angles = backdrop.view_angles(sweep.poses[index])
    windows = backdrop.split_windows(len(sweep), index, overlap)
    held = np.zeros(len(sweep), bool)
    for a, b in windows.values():
        held[a:b] = True
    assert windows["query"] == (64, 80)
    for seed in range(4):
        for split in ("train", "test"):
            s = backdrop.choose_stretches(np.random.default_rng(seed), len(sweep), index, overlap, angles, split,
                                          (4, 5))
            assert np.array_equal(s.auxiliary, s.query + 1) and np.all(np.diff(s.query) == 2)
            assert min(abs(s.reference[:, None] - s.query[None]).min(), 99) >= backdrop.MIN_GAP
            frames = np.concatenate([s.reference, s.query, s.auxiliary])
            assert held[frames].all() if split == "test" else not held[frames].any()
            if split == "test":
                assert ((s.query >= windows["query"][0]) & (s.query < windows["query"][1])).all()


def _turned(yaw_deg: float, roll_deg: float = 0.0) -> np.ndarray:
    """A cam_from_world pose turned by yaw about the world's y axis, then rolled about its own optical axis."""
    yaw, roll = np.radians(yaw_deg), np.radians(roll_deg)
    turn = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
    spin = np.array([[np.cos(roll), -np.sin(roll), 0], [np.sin(roll), np.cos(roll), 0], [0, 0, 1]])
    pose = np.eye(4)
    pose[:3, :3] = spin @ turn
    return pose


def test_a_wider_viewpoint_draws_references_that_look_at_the_query_from_other_directions():
    """``viewpoint`` 0 draws among the stretch pairs that see at least 0.75 of the best overlap (the draw before the
    setting existed); 1 among the fifth, of those that see half of it, whose views differ most in direction. The
    angle is between optical axes: a camera rolled about its axis looks the same way."""
    angles = backdrop.view_angles(np.stack([_turned(0), _turned(30), _turned(90), _turned(30, roll_deg=45)]))
    assert angles[0, 1:] == pytest.approx([30, 90, 30], abs=1e-6) and angles[1, 3] == pytest.approx(0, abs=1e-4)
    rng = np.random.default_rng(0)
    candidates = [(float(o), float(a), k, k) for k, (o, a) in enumerate(zip(rng.uniform(0.2, 1, 200),
                                                                            rng.uniform(0, 40, 200)))]
    best = max(c[0] for c in candidates)
    assert backdrop.keep_viewpoints(candidates, 0.0) == [c for c in candidates if c[0] >= 0.75 * best]
    seen_half = [c for c in candidates if c[0] >= 0.5 * best]
    wide = backdrop.keep_viewpoints(candidates, 1.0)
    assert len(wide) == int(np.ceil(0.2 * len(seen_half))) and set(wide) <= set(seen_half)
    assert min(c[1] for c in wide) >= max(c[1] for c in seen_half if c not in wide)
    # a sweep whose frames 40-79 look at everything from 40 degrees away (5 elsewhere), every frame seeing all:
    # with viewpoint 1 every reference stretch starts there; the draw of viewpoint 0 does not care
    n, index = 200, np.arange(0, 200, 5)
    overlap = np.ones((len(index), len(index)))
    angles = np.where((index >= 40) & (index < 80), 40.0, 5.0)[None].repeat(len(index), 0)
    starts = {v: [backdrop.choose_stretches(np.random.default_rng(seed), n, index, overlap, angles, "train", (10, 10),
                                            v).reference.min() for seed in range(20)] for v in (0.0, 1.0)}
    assert all(40 <= s < 80 for s in starts[1.0]) and not all(40 <= s < 80 for s in starts[0.0])


def test_the_viewpoint_of_a_backdrop_pair_is_a_setting_that_keeps_cached_pairs(real):
    """``annotate synth --backdrop DIR --viewpoint V`` reaches the conf (it was refused); 0, the draw before the
    setting existed, hashes as pairs cached then, so they stay valid; another value is another pair."""
    args = build_parser().parse_args(["synth", "--out", "x", "--backdrop", str(real / "redkitchen"),
                                      "--viewpoint", "1"])
    conf = synth_conf(args)
    assert conf["viewpoint"] == 1.0
    before = {k: v for k, v in conf.items() if k != "viewpoint"}
    assert generate._conf_hash(dict(conf, viewpoint=0.0), 2, 0) == generate._conf_hash(before, 2, 0)
    assert generate._conf_hash(conf, 2, 0) != generate._conf_hash(before, 2, 0)
    assert data.SPLIT_SYNTH["train-backdrop-wide"]["viewpoint"] == 1.0
    assert train._source("train-backdrop-wide") == "backdrop"


def test_eval_model_measures_on_held_out_backdrop_pairs_of_a_wider_viewpoint(real, tmp_path, capsys, monkeypatch):
    """``annotate eval model --preset backdrop --viewpoint 1``: the held-out test pairs are drawn with the setting
    (their own folder beside the default's) and the result says it."""
    monkeypatch.setitem(generate.confs["backdrop"], "frames", [4, 5])  # short pairs: the test sweep has 80 frames
    monkeypatch.setitem(generate.confs["backdrop"], "size", list(SIZE))
    work = tmp_path / "eval"
    assert cli(["-q", "eval", "model", "--preset", "backdrop", "--viewpoint", "1", "--real-train", str(real),
                "--pairs", "1", "--keyframes", "4", "--work", str(work), "--cache", str(tmp_path / "cache"),
                "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["viewpoint"] == 1.0 and result["pairs"] == 1
    (pair,) = (work / "pairs").glob("backdrop-viewpoint1-0/pair_*")
    meta = json.loads((pair / "meta.json").read_text())
    assert meta["conf"]["viewpoint"] == 1.0 and meta["backdrop"]["split"] == "test"


def test_vscdnet_trains_on_backdrop_pairs_and_no_change_photos(pair, real, tmp_path):
    packed = data.pack(pair, 64, tmp_path / "cache")
    labels = LabelSet.open(pair / "gt")
    assert packed.masks.shape[0] == len(labels.frames) and packed.masks.max() > 0
    assert 0 < packed.overlap.max() <= 1  # the stretches see the same floor
    no_change = data.pack_no_change(real / "hope_nochange" / "scene_0000", 64, tmp_path / "cache")
    assert len(no_change) == 3 * 2 and all(p.masks.max() == 0 and len(p.ref) == 1 for p in no_change)
    out = tmp_path / "model"
    assert cli(["-q", "train", "model", "--conf", "smoke-real", "--out", str(out), "--cache", str(tmp_path / "cache"),
         "--real", str(real)]) == 0
    info = json.loads((out / "model.json").read_text())
    assert info["splits"]["train-backdrop"]["preset"] == "backdrop"
    assert info["no_change_photos"] == [f"scene_{s:04d}" for s in range(data.NOCHANGE_TRAIN_SCENES)]
    with pytest.raises(InputError, match="--real"):
        train.check_real(train.confs["smoke-real"], None)


def test_every_no_change_split_is_generated_without_change_and_trains_as_no_change(real, tmp_path):
    """A split named no-change (for training or for validation, so that the checkpoint's choice pays for false
    alarms) holds pairs whose every query label is empty, and its samples count as the mix's no-change share."""
    splits = [s for s in data.SPLITS if "nochange" in s]
    assert "val-backdrop-nochange" in splits
    for split in splits:
        (pair,) = data.generate_split(split, 1, tmp_path / split, {"frames": [4, 5], "size": list(SIZE)}, False, real)
        labels = LabelSet.open(pair / "gt")
        assert labels.frames and all(labels.mask(f).max() == 0 for f in labels.frames), split
        assert train._source(split) == "no-change"


def test_synth_backdrop_options_are_checked(real, tmp_path, capsys):
    for argv, words in ((["--backdrop", str(real / "redkitchen"), "--motion-blur", "0.3"], "motion_blur"),
                        (["--split", "test"], "--backdrop"),
                        (["--relight", "0.5"], "--backdrop"),
                        (["--backdrop", str(real / "redkitchen"), "--preset", "hard"], "--preset"),
                        (["--backdrop", str(tmp_path)], "7-Scenes")):
        assert cli(["synth", "--out", str(tmp_path / "out"), *argv]) != 0
        assert words in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
    for argv in (["--viewpoint", "0.5"], ["--viewpoint", "0.5", "--no-change", "test", "--real-train", str(real)]):
        assert cli(["eval", "model", "--work", str(tmp_path / "eval"), *argv]) != 0  # generated presets set their own
        assert "--viewpoint goes with --preset backdrop" in capsys.readouterr().err
    assert not (tmp_path / "eval").exists()


def test_the_model_continued_on_real_images_ships_beside_the_default_with_the_encoder_it_learned():
    from vscd_model.build import load_model, model_dir

    _, info = load_model("bundled-real")
    _, default = load_model("bundled")
    assert info["model"]["encoder"] == default["model"]["encoder"] and "train-backdrop" in info["splits"]
    assert info["train"]["train_encoder"] > 0  # its encoder learned with the heads: the default's graph, new weights
    tuned, base = (onnx.load(model_dir(m) / "encoder.onnx") for m in ("bundled-real", "bundled"))
    assert [n.op_type for n in tuned.graph.node] == [n.op_type for n in base.graph.node]
    weights = [{t.name: numpy_helper.to_array(t) for t in m.graph.initializer} for m in (tuned, base)]
    assert {k: v.shape for k, v in weights[0].items()} == {k: v.shape for k, v in weights[1].items()}
    assert any(not np.array_equal(v, weights[1][k]) for k, v in weights[0].items())
    assert "non-commercial" in (model_dir("bundled-real") / "MODEL_CARD.md").read_text()
