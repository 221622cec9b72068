"""VSCDNet around the model: training data, training, loading, `annotate predict`, `annotate score
--model`, the image baseline, and the held-out check of `annotate eval model`."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from annotator.cli import main as cli
from annotator.errors import InputError
from vscd_model import data, train
from vscd_model.baseline import ImageDifferenceBaseline
from vscd_model.build import load_model
from vscd_model.evaluate import check_held_out
from vscd_model.predict import read_keyframes


@pytest.fixture(scope="module")
def smoke_model(tmp_path_factory):
    root = tmp_path_factory.mktemp("vscd_smoke")
    info = train.main(train.confs["smoke"], root / "model", root / "cache", progress=False)
    return root / "model", info


def test_smoke_training_keeps_the_best_validation_checkpoint(smoke_model):
    folder, info = smoke_model
    assert info["best_val_f1"] == max(h["val_f1"] for h in info["history"])
    assert {s["seed"] for s in info["splits"].values()} == {data.SPLITS["train-default"][0],
                                                            data.SPLITS["val-default"][0]}
    model, card = load_model(folder)
    assert card["model"]["encoder"]["input_size"] == 64
    assert not model.training


def test_load_model_rejects_what_it_cannot_use(smoke_model, tmp_path):
    folder, _ = smoke_model
    with pytest.raises(InputError, match="not a VSCDNet model folder"):
        load_model(tmp_path)
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "weights.pt").write_bytes((folder / "weights.pt").read_bytes())
    card = json.loads((folder / "model.json").read_text())
    card["model"]["encoder"]["embed_dim"] = 48
    (bad / "model.json").write_text(json.dumps(card))
    with pytest.raises(InputError, match="do not fit"):
        load_model(bad)


def test_predict_writes_keyframes_then_every_frame(smoke_model, video_pair, tmp_path):
    folder, _ = smoke_model
    ref, query = video_pair / "reference.mp4", video_pair / "query.mp4"
    out = tmp_path / "pred"
    assert cli(["-q", "predict", "--ref", str(ref), "--query", str(query), "--out", str(out), "--model", str(folder),
                "--keyframes", "8"]) == 0
    summary = json.loads((out / "predictions.json").read_text())
    n_query = json.loads((video_pair / "meta.json").read_text())["recordings"]["query"]["frames"]
    keys = np.linspace(0, n_query - 1, 8).round().astype(int).tolist()
    assert summary["query_keyframes"] == keys
    assert sorted(int(p.stem) for p in (out / "masks").glob("*.png")) == sorted(set(keys))
    import cv2

    for f in keys:
        prob = cv2.imread(str(out / "prob" / f"{f:06d}.png"), cv2.IMREAD_UNCHANGED)
        mask = cv2.imread(str(out / "masks" / f"{f:06d}.png"), cv2.IMREAD_UNCHANGED)
        assert prob.shape == mask.shape == (240, 320)
        assert np.array_equal(mask > 0, prob >= 128) or abs(int((mask > 0).sum()) - int((prob >= 128).sum())) < 50
    for row in summary["frames"]:
        assert row["best_reference_frame"] in summary["reference_keyframes"]
        assert row["best_reference_frame"] in row["reference_candidates"] or row["reference_candidates"]
    assert cli(["-q", "predict", "--ref", str(ref), "--query", str(query), "--out", str(out), "--model", str(folder),
                "--keyframes", "8", "--all-frames"]) == 0
    summary = json.loads((out / "predictions.json").read_text())
    assert [r["frame"] for r in summary["frames"]] == list(range(n_query))
    for r in summary["frames"]:
        if not r["keyframe"]:
            assert r["from_keyframe"] == min(keys, key=lambda k: abs(k - r["frame"]))
    assert len(list((out / "masks").glob("*.png"))) == n_query


def test_score_with_a_model_equals_scoring_its_predictions(smoke_model, video_pair, tmp_path, capsys):
    folder, _ = smoke_model
    args = ["--ref", str(video_pair / "reference.mp4"), "--query", str(video_pair / "query.mp4")]
    assert cli(["-q", "predict", *args, "--out", str(tmp_path / "p"), "--model", str(folder), "--keyframes", "6"]) == 0
    capsys.readouterr()
    assert cli(["-q", "score", "--labels", str(video_pair), "--pred", str(tmp_path / "p"), "--json"]) == 0
    from_pred = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert cli(["-q", "score", "--labels", str(video_pair), "--model", str(folder), *args, "--keyframes", "6",
                "--json"]) == 0
    from_model = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert from_model["overall"] == from_pred["overall"]
    assert from_model["pairs"][0]["frames"] == 6


def test_predict_bad_input_is_one_line_and_keeps_existing_output(smoke_model, video_pair, tmp_path, capsys):
    folder, _ = smoke_model
    out = tmp_path / "kept"
    out.mkdir()
    (out / "note.txt").write_text("earlier results")
    rc = cli(["-q", "predict", "--ref", str(tmp_path / "missing.mp4"), "--query", str(video_pair / "query.mp4"),
              "--out", str(out), "--model", str(folder)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "missing.mp4" in err
    assert (out / "note.txt").read_text() == "earlier results"
    rc = cli(["-q", "predict", "--ref", str(video_pair / "reference.mp4"), "--query", str(video_pair / "query.mp4"),
              "--out", str(out), "--model", str(tmp_path)])
    assert rc == 2 and "not a VSCDNet model folder" in capsys.readouterr().err
    rc = cli(["-q", "score", "--labels", str(video_pair), "--model", str(folder)])
    assert rc == 2 and "--ref" in capsys.readouterr().err


def test_sampler_keeps_frames_masks_and_overlap_together(monkeypatch):
    monkeypatch.setattr(data, "_photometric", lambda rng, frames: frames)
    nq, nr, S = 40, 50, 8
    query = np.zeros((nq, S, S, 3), np.uint8)
    query[:, :, : S // 2, 0] = np.arange(nq)[:, None, None]  # left half carries the frame index
    masks = np.zeros((nq, S, S), np.float32)
    masks[:, :, : S // 2] = 1
    ref = np.zeros((nr, S, S, 3), np.uint8)
    ref[..., 1] = np.arange(nr)[:, None, None]
    overlap_best = (np.arange(nq) * 7 + 11) % nr  # each query frame's best reference view, unsynchronised
    overlap = np.arange(nq)[:, None] * 1000.0 + np.arange(nr)[None]  # encodes (q, r) for the bookkeeping check
    overlap[np.arange(nq), overlap_best] += 1e6
    sampler = data.KeyframeSampler([data.PackedPair("p", ref, query, masks, overlap)], 5, 7, seed=0)
    flips = reversals = 0
    for _ in range(40):
        s = sampler.sample()
        flipped = s.masks[0, 0, -1] == 1
        flips += flipped
        qi = s.query[:, 0, -1 if flipped else 0, 0].astype(int)
        ri = s.ref[:, 0, 0, 1].astype(int)
        assert np.array_equal(s.overlap % 1e6, qi[:, None] * 1000.0 + ri[None])
        assert np.all(s.masks[:, :, (S // 2 if flipped else 0):(S if flipped else S // 2)] == 1)
        step = np.diff(qi)
        assert np.all(step > 0) or np.all(step < 0)
        reversals += step[0] < 0
        assert np.all(np.diff(ri) * np.sign(step[0]) >= 0)
        assert (qi.max() - qi.min()) >= 0.33 * (nq - 1) * 0.6
        best = (overlap_best[qi][:, None] - ri[None]).__abs__().min(1)  # a reference near each query's best view...
        assert np.sum(best <= 2) >= 3  # ...for most sampled query frames
    assert 5 < flips < 35 and 5 < reversals < 35


def test_keyframe_sample_is_the_paper_rule():
    p = data.PackedPair("p", np.zeros((10, 4, 4, 3), np.uint8), np.zeros((7, 4, 4, 3), np.uint8),
                        np.zeros((7, 4, 4), np.float32), np.arange(70.0).reshape(7, 10))
    s = data.keyframe_sample(p, 32)
    qi = np.linspace(0, 6, 32).round().astype(int)
    ri = np.linspace(0, 9, 32).round().astype(int)
    assert np.array_equal(s.overlap, qi[:, None] * 10.0 + ri[None])


def test_baseline_ignores_lighting_and_finds_a_pasted_object(video_pair):
    _, frames = read_keyframes(video_pair / "reference.mp4", 4)
    base = ImageDifferenceBaseline()
    same = base.predict(frames, frames)
    assert all(not f.mask.any() for f in same)
    darker = [np.clip(f.astype(np.float32) * 0.7 + 10, 0, 255).astype(np.uint8) for f in frames]
    assert all(f.mask.mean() < 0.01 for f in base.predict(frames, darker))
    rng = np.random.default_rng(0)
    pasted = [f.copy() for f in frames]
    patch = np.zeros((60, 60), bool)
    patch[:, :] = True
    for f in pasted:
        f[100:160, 130:190] = rng.integers(0, 255, (60, 60, 3), dtype=np.uint8)
    truth = np.zeros((240, 320), bool)
    truth[100:160, 130:190] = True
    for f in base.predict(frames, pasted):
        inter, union = (f.mask & truth).sum(), (f.mask | truth).sum()
        assert inter / union > 0.6


def test_evaluation_refuses_the_models_own_seeds(smoke_model):
    folder, _ = smoke_model
    with pytest.raises(InputError, match="val-default split"):
        check_held_out(folder, data.SPLITS["val-default"][0])
    check_held_out(folder, 0)


def test_training_losses_are_zero_only_for_the_truth():
    target = torch.zeros(2, 1, 8, 8)
    target[0, :, 2:5, 2:5] = 1
    perfect = (target * 2 - 1) * 30
    assert train.mask_loss(perfect, target) < 1e-3
    assert train.mask_loss(-perfect, target) > 1.0
    overlap = torch.tensor([[0.0, 0.5, 0.5], [0.0, 0.0, 0.0]])
    good = torch.tensor([[1e-6, 0.5, 0.5], [1 / 3, 1 / 3, 1 / 3]])
    bad = torch.tensor([[0.98, 0.01, 0.01], [1 / 3, 1 / 3, 1 / 3]])
    assert train.alignment_loss(good, overlap) < train.alignment_loss(bad, overlap)
    assert abs(float(train.alignment_loss(good, overlap)) - np.log(2)) < 1e-3  # the row without overlap is skipped


def test_frozen_segmenter_encoder_is_the_segmenters_own_and_trains_from_cached_tokens(tmp_path, video_pair):
    import onnxruntime as ort

    from annotator.segment.onnx_models import BUNDLED_DIR
    from vscd_model.modeling.segmenter_encoder import SegmenterEncoder, make_resizable

    make_resizable(BUNDLED_DIR / "encoder.onnx", tmp_path / "enc.onnx")
    full = ort.InferenceSession(str(BUNDLED_DIR / "encoder.onnx"), providers=["CPUExecutionProvider"])
    enc = SegmenterEncoder(tmp_path / "enc.onnx", input_size=512, scale=2)
    x = torch.randn(1, 3, 512, 512)
    big = torch.nn.functional.interpolate(x, size=(1024, 1024), mode="bilinear", align_corners=False).numpy()
    (reference,) = full.run(["image_embeddings"], {"images": big})
    assert np.allclose(enc(x).numpy(), reference[:, :128], atol=1e-4)  # the semantic stride-16 channels
    assert SegmenterEncoder(tmp_path / "enc.onnx", input_size=64,
                            scale=2)(torch.randn(3, 3, 64, 64)).shape == (3, 128, 8, 8)
    # under bfloat16 autocast the same graph runs as torch convolutions: float32 torch equals onnxruntime
    import onnx

    from vscd_model.modeling.segmenter_encoder import ConvGraph, fold_upsampling

    graph = enc._torch_graph()  # its first convolution takes the frames themselves (the upsampling folded in)
    assert enc._folded and graph.convs[0].stride == (2, 2)
    assert fold_upsampling(torch.nn.Conv2d(3, 8, 3)) is None  # only a 4×4 stride-4 patchifying convolution folds
    with torch.no_grad():
        assert torch.allclose(graph(enc._graph_input(x)), enc(x), atol=1e-4)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            tokens = enc(x)
    assert tokens.dtype == torch.float32 and (tokens - enc(x)).abs().max() < 0.05 * enc(x).abs().max()
    with pytest.raises(ValueError, match="Conv/Relu/Add"):  # the whole encoder has two outputs and other operators
        ConvGraph(onnx.load(str(BUNDLED_DIR / "encoder.onnx")))

    info = train.main(train.confs["smoke-segmenter"], tmp_path / "model", tmp_path / "cache", progress=False)
    assert (tmp_path / "model" / "encoder.onnx").is_file()
    assert list((tmp_path / "cache" / "packed").glob("*/ref_tokens_*.npy"))
    model, _ = load_model(tmp_path / "model")
    assert model.encoder.frozen and info["parameters"] > 0
    out = tmp_path / "pred"
    assert cli(["-q", "predict", "--ref", str(video_pair / "reference.mp4"), "--query", str(video_pair / "query.mp4"),
                "--out", str(out), "--model", str(tmp_path / "model"), "--keyframes", "4"]) == 0
    assert len(list((out / "masks").glob("*.png"))) == 4
    (tmp_path / "model" / "encoder.onnx").unlink()
    with pytest.raises(InputError, match="encoder file is missing"):
        load_model(tmp_path / "model")


def test_training_continues_from_a_model_with_the_same_settings(smoke_model, tmp_path):
    folder, first = smoke_model
    info = train.main(dict(train.confs["smoke"], iters=2, lr=0.0), tmp_path / "more", tmp_path / "cache",
                      progress=False, init=folder)  # learning rate 0: the weights must stay the initial ones
    assert info["continued_from"]["history"] == first["history"]
    start, continued = load_model(folder)[0].state_dict(), load_model(tmp_path / "more")[0].state_dict()
    assert all(torch.equal(start[k], continued[k]) for k in start if not k.endswith("num_batches_tracked")
               and "running" not in k)
    other = dict(train.confs["smoke"], model={"encoder": dict(train.SMALL_ENCODER, input_size=64, embed_dim=32),
                                              "heads": {}})
    with pytest.raises(InputError, match="model settings differ"):
        train.main(other, tmp_path / "bad", tmp_path / "cache", progress=False, init=folder)


def test_heads_continue_over_the_bundled_segmenters_encoder_when_the_conf_says_so(tmp_path):
    import shutil

    from annotator.segment.onnx_models import BUNDLED_DIR
    from vscd_model.modeling.segmenter_encoder import make_resizable

    conf = train.confs["smoke-segmenter"]
    train.main(conf, tmp_path / "start", tmp_path / "cache", progress=False)
    base = Path(__file__).parents[1] / "vscd_model" / "bundled" / "encoder.onnx"  # another encoder, same kind
    shutil.copyfile(base, tmp_path / "start" / "encoder.onnx")
    make_resizable(BUNDLED_DIR / "encoder.onnx", tmp_path / "segmenter.onnx")
    for encoder_from, expected in ((None, base), ("segmenter", tmp_path / "segmenter.onnx")):
        out = tmp_path / f"continued-{encoder_from}"
        train.main(dict(conf, iters=2, lr=0.0, encoder_from=encoder_from), out, tmp_path / "cache",
                   progress=False, init=tmp_path / "start")  # learning rate 0: the heads stay the initial ones
        assert (out / "encoder.onnx").read_bytes() == expected.read_bytes()
        start, continued = load_model(tmp_path / "start")[0].state_dict(), load_model(out)[0].state_dict()
        assert all(torch.equal(start[k], continued[k]) for k in start if not k.endswith("num_batches_tracked")
                   and "running" not in k)
    assert base.read_bytes() != (tmp_path / "segmenter.onnx").read_bytes()


def test_a_tuned_segmenter_encoder_writes_what_it_learned_into_its_onnx_file(tmp_path):
    from annotator.segment.onnx_models import BUNDLED_DIR
    from vscd_model.modeling.segmenter_encoder import SegmenterEncoder, TunedSegmenterEncoder, make_resizable

    make_resizable(BUNDLED_DIR / "encoder.onnx", tmp_path / "enc.onnx")
    frozen = SegmenterEncoder(tmp_path / "enc.onnx", input_size=64, scale=2)
    tuned = TunedSegmenterEncoder(frozen)
    x = torch.randn(2, 3, 64, 64)
    with torch.no_grad():
        assert torch.allclose(tuned(x), frozen(x), atol=1e-4)  # the same encoder before it learns
        for conv in tuned.graph.convs[::3]:  # as if it had learned
            conv.weight.mul_(1.2)
        learned = tuned(x)
    assert (learned - frozen(x)).abs().max() > 0.1
    tuned.save(tmp_path / "tuned.onnx")
    assert torch.allclose(SegmenterEncoder(tmp_path / "tuned.onnx", input_size=64, scale=2)(x), learned, atol=1e-4)


def test_vscdnet_trains_its_segmenter_encoder_and_ships_it_as_onnx(tmp_path):
    import onnx
    from onnx import numpy_helper

    from annotator.segment.onnx_models import BUNDLED_DIR
    from vscd_model.modeling.segmenter_encoder import make_resizable

    conf = dict(train.confs["smoke-segmenter"], train_encoder=1.0)
    info = train.main(conf, tmp_path / "model", tmp_path / "cache", progress=False)
    assert info["train"]["train_encoder"] == 1.0
    assert not list((tmp_path / "cache" / "packed").glob("*/ref_tokens_*.npy"))  # no tokens cached: they change
    make_resizable(BUNDLED_DIR / "encoder.onnx", tmp_path / "start.onnx")
    start, trained = ({t.name: numpy_helper.to_array(t) for t in onnx.load(str(f)).graph.initializer}
                      for f in (tmp_path / "start.onnx", tmp_path / "model" / "encoder.onnx"))
    assert start.keys() == trained.keys() and any(not np.array_equal(start[k], trained[k]) for k in start)
    model, _ = load_model(tmp_path / "model")  # weights.pt holds the heads; the encoder is the ONNX file, frozen
    assert model.encoder.frozen and not any(k.startswith("encoder.") for k in torch.load(
        tmp_path / "model" / "weights.pt", weights_only=True))
    with pytest.raises(InputError, match="train_encoder"):
        train.main(dict(train.confs["smoke"], train_encoder=1.0), tmp_path / "bad", tmp_path / "cache",
                   progress=False)


def test_exact_token_flow_carries_reference_pixels_onto_the_query(video_pair, tmp_path):
    from annotator.synth.groundtruth import overlap_matrix
    from vscd_model.modeling.correspondence import warp

    geometry = data.pack_geometry(video_pair, tmp_path)
    assert (tmp_path / "depth.npz").is_file()
    ref, query = data.read_frames(video_pair / "reference.mp4"), data.read_frames(video_pair / "query.mp4")
    grid = 48
    geometry.ref_poses[3] = geometry.query_poses[3]  # a reference frame at a query frame's pose: no motion
    geometry.ref_depth[3] = geometry.query_depth[3]
    same, valid_same = data.token_flow(geometry, np.array([3]), np.array([3]), grid)
    assert valid_same.mean() > 0.9 and np.abs(same[:, :, valid_same[0]]).max() < 1e-3
    geometry = data.pack_geometry(video_pair, tmp_path)  # from the packed depth
    overlap = overlap_matrix(video_pair, "query", "reference", step=16)
    qs = np.arange(0, len(query), 6)
    rs = overlap[qs].argmax(1)
    flow, valid = data.token_flow(geometry, qs, rs, grid)
    small = lambda f: torch.from_numpy(  # noqa: E731
        cv2.resize(f, (grid, grid), interpolation=cv2.INTER_AREA).astype(np.float32))
    for n, (q, r) in enumerate(zip(qs, rs)):
        v = valid[n]
        assert v.mean() > 0.3
        r_img = small(ref[r]).permute(2, 0, 1)[None]
        warped = warp(r_img, torch.from_numpy(flow[n:n + 1]))[0].permute(1, 2, 0).numpy()
        q_img = small(query[q]).numpy()
        assert np.abs(warped - q_img)[v].mean() < 0.6 * np.abs(r_img[0].permute(1, 2, 0).numpy() - q_img)[v].mean()


def test_the_bar_for_a_single_sighting_is_where_a_model_s_regions_are_true_as_often_as_the_default_s():
    from vscd_model.postprocess import region_scores, sighting_score

    prob = np.zeros((40, 40), np.float32)
    prob[2:10, 2:10] = 0.95   # a changed region
    prob[20:30, 20:30] = 0.8  # half changed: true
    prob[2:6, 30:34] = 0.7    # unchanged: false
    prob[35, 35] = 0.99       # one pixel, under the minimum region
    target = np.zeros((40, 40), np.float32)
    target[2:10, 2:10] = 1
    target[20:25, 20:30] = 1
    assert sorted(region_scores(prob, target, 0.5, 0.005)) == [(pytest.approx(0.7), False), (pytest.approx(0.8), True),
                                                               (pytest.approx(0.95), True)]
    scored = [(0.95, True)] * 9 + [(0.91, False)] + [(0.85, False)] * 3 + [(0.81, True)] * 3
    assert sighting_score(scored, 0.95) == 0.92  # from 0.92 on 9 of 9 true
    assert sighting_score(scored, 0.9) == 0.86   # from 0.86 on 9 of 10; from 0.82, 9 of 13
    assert sighting_score(scored, 0.7) == 0.5    # from 0.5 on 12 of 16: the lowest bar that reaches it
    assert sighting_score([(0.95, False)], 0.9) == 0.98  # never reached: the highest bar


def test_train_calibrate_writes_the_bar_measured_on_the_model_s_own_validation_pairs(smoke_model, tmp_path):
    import shutil

    from annotator.io.atomic import write_manifest
    from vscd_model.postprocess import sighting_score

    folder, info = smoke_model
    copy = tmp_path / "model"
    shutil.copytree(folder, copy)
    old = {k: v for k, v in info.items() if k != "sighting_score"}  # a model trained before the bar was calibrated
    old["threshold"] = 0.2  # (4 training steps mark nothing at 0.5): the bar is measured at the folder's threshold
    (copy / "model.json").write_text(json.dumps(old))
    cache = folder.parent / "cache"
    code = cli(["-q", "train", "calibrate", "--model", str(copy), "--cache", str(cache)])
    assert code == 2 and "sighting_score" not in json.loads((copy / "model.json").read_text())  # no manifest
    write_manifest(copy, "train model")
    assert cli(["-q", "train", "calibrate", "--model", str(copy), "--cache", str(cache)]) == 0
    card = json.loads((copy / "model.json").read_text())
    model, _ = load_model(copy)
    pairs = [p for name, split in card["splits"].items() if name.startswith("val")
             for p in data.pack_all(data.generate_split(name, split["pairs"], cache, card["synth"], False), 64, cache)]
    v = train.validate(model, pairs, card["keyframes"], (card["threshold"], card["min_area"]))
    assert card["sighting_score"] == sighting_score(v["regions"]) and v["regions"]
    assert {k: card[k] for k in old} == old  # nothing else changed
