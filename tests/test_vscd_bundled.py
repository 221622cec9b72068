"""The shipped VSCDNet: size, provenance, and that its probabilities rank changed pixels above
unchanged ones on the bundled example (a pair the model never saw)."""

import json
from pathlib import Path

import numpy as np

from annotator.io.labels import LabelSet
from vscd_model import data
from vscd_model.build import BUNDLED_DIR, load_model
from vscd_model.predict import read_keyframes
from vscd_model.predictor import VSCDPredictor

EXAMPLE = Path(__file__).parents[1] / "examples" / "pair_0000"


def test_bundled_model_is_small_described_and_held_out_from_the_example():
    for f in BUNDLED_DIR.iterdir():
        assert f.stat().st_size <= 20 * 2 ** 20, f
    card = json.loads((BUNDLED_DIR / "model.json").read_text())
    assert (BUNDLED_DIR / "MODEL_CARD.md").is_file()
    example_seed = json.loads((EXAMPLE / "meta.json").read_text())["seed"]
    assert all(s["seed"] != example_seed and s["seed"] == data.SPLITS[name][0] for name, s in card["splits"].items())
    assert card["best_val_f1"] == max(h["val_f1"] for h in card["history"])


def _auc(pos: np.ndarray, neg: np.ndarray) -> float:
    """P(score of a changed pixel > an unchanged one), ties counted half (probabilities in 1/255 steps)."""
    hp = np.bincount(np.round(pos * 255).astype(int), minlength=256).astype(float)
    hn = np.bincount(np.round(neg * 255).astype(int), minlength=256).astype(float)
    below = np.cumsum(hn) - hn
    return float((hp * (below + 0.5 * hn)).sum() / (hp.sum() * hn.sum()))


def test_bundled_probabilities_rank_changed_pixels_above_unchanged_ones():
    model, _ = load_model("bundled")
    labels = LabelSet.open(EXAMPLE / "gt")
    _, ref = read_keyframes(EXAMPLE / "reference.mp4", 32)
    qi, query = read_keyframes(EXAMPLE / "query.mp4", 32, labels.frames)
    pred = VSCDPredictor(model).predict(ref, query)
    masks = [labels.mask(q) for q in qi]
    pos = np.concatenate([p[m] for p, m in zip(pred.probs, masks)])
    neg = np.concatenate([p[~m] for p, m in zip(pred.probs, masks)])
    assert _auc(pos, neg) > 0.8
    assert pos.mean() > 5 * neg.mean()


def test_real_dev_protocol_scores_same_and_cross_view(tmp_path, capsys, real_data):
    """``annotate eval model --real``: every masked ObChange frame scored against all of scene1 and
    against scene1 without the frame of its own viewpoint, with an overlay per frame and setting."""
    import json

    from annotator.cli import main as cli

    code = cli(["-q", "eval", "model", "--real", str(real_data), "--overlays", str(tmp_path / "ov")])
    assert code == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    masked = {(o["room"], o["frame"]) for o in
              json.loads((real_data / "obchange_masks" / "objects.json").read_text())["objects"]}
    assert len(result["frames"]) == len(masked) == 4
    for row in result["frames"]:
        room = row["frame"].split("/")[0]
        sweep = len(list((real_data / "obchange" / room / "scene1").glob("*.jpg")))
        assert row["same_view"]["reference_frames"] == sweep and row["cross_view"]["reference_frames"] == sweep - 1
        assert 0 <= row["cross_view"]["f1"] <= 1 and 0 <= row["same_view"]["false_alarm_share"] < 1
    assert len(list((tmp_path / "ov").glob("*_cross_view.png"))) == 4


def test_bfloat16_and_float32_predictions_agree():
    """The predictor's bfloat16 path (autocast, channels-last, the encoder as torch convolutions) gives
    the float32 masks up to a few boundary pixels."""
    import pytest

    from vscd_model.build import mask_settings
    from vscd_model.postprocess import binarize

    _, ref = read_keyframes(EXAMPLE / "reference.mp4", 8)
    _, query = read_keyframes(EXAMPLE / "query.mp4", 8)
    runs = {}
    for precision in ("float32", "bfloat16"):
        model, info = load_model("bundled")
        predictor = VSCDPredictor(model, precision=precision)
        assert predictor.bfloat16 == (precision == "bfloat16")
        runs[precision] = predictor.predict(ref, query)
    a, b = runs["float32"], runs["bfloat16"]
    # the encoder's bfloat16 tokens move P_frame a little: the same anchors, near-ties may swap places
    assert [c[0] for c in a.candidates] == [c[0] for c in b.candidates]
    assert np.abs(a.matching - b.matching).max() < 0.01
    assert all(0 <= n <= len(c) for n, c in zip(a.aligned, a.candidates))
    assert sum(a.aligned) > 0  # the example's textured rooms: the prior aligns some candidates by a homography
    assert np.abs(a.probs - b.probs).mean() < 0.001
    threshold, min_area = mask_settings(info)
    masks = [(binarize(p, threshold, min_area), binarize(q, threshold, min_area)) for p, q in zip(a.probs, b.probs)]
    assert np.mean([(m != n).mean() for m, n in masks]) < 0.001
    assert sum(m.sum() for m, _ in masks) > 0  # there is change to agree on
    with pytest.raises(ValueError, match="precision"):
        VSCDPredictor(model, precision="float16")


def test_predict_says_which_keyframes_no_reference_could_be_aligned(tmp_path, capsys):
    from annotator.cli import main as cli

    out = tmp_path / "pred"
    assert cli(["-q", "predict", "--ref", str(EXAMPLE / "reference.mp4"), "--query", str(EXAMPLE / "query.mp4"),
                "--out", str(out), "--keyframes", "12"]) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    rows = json.loads((out / "predictions.json").read_text())["frames"]
    assert all(0 <= r["aligned_candidates"] <= len(r["reference_candidates"]) for r in rows)
    assert printed["unaligned_keyframes"] == [r["frame"] for r in rows if r["aligned_candidates"] == 0]


def test_float32_prediction_in_onnxruntime_gives_the_torch_probabilities():
    """In float32 the predictor runs the change head, decoder and matching projection in onnxruntime and the
    rest channels-last (both faster on CPUs); its probabilities are the plain NCHW torch model's up to rounding."""
    import torch

    from vscd_model.onnx_heads import OnnxModule

    _, ref = read_keyframes(EXAMPLE / "reference.mp4", 8)
    _, query = read_keyframes(EXAMPLE / "query.mp4", 8)
    model, _ = load_model("bundled")
    predictor = VSCDPredictor(model, precision="float32")
    assert all(isinstance(m, OnnxModule) for m in (predictor.model.change_head, predictor.model.decoder,
                                                    predictor.model.match_proj))
    assert not isinstance(model.decoder, OnnxModule)  # the model itself keeps its torch modules
    conv = next(m for m in model.modules() if isinstance(m, torch.nn.Conv2d) and m.weight.shape[-1] > 1)
    assert conv.weight.is_contiguous(memory_format=torch.channels_last)
    fast = predictor.predict(ref, query)
    predictor.model = model.to(memory_format=torch.contiguous_format)
    plain = predictor.predict(ref, query)
    assert fast.candidates == plain.candidates
    assert np.abs(fast.probs - plain.probs).max() < 1e-4 and fast.probs.max() > 0.5
