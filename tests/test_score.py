"""annotate score: the paper's frame-wise F1 and the other figures, on exact labels."""

import json
import shutil

import cv2
import numpy as np
import pytest

from annotator import score
from annotator.cli import main as cli
from annotator.errors import InputError
from annotator.io.labels import LabelSet


def _predict(labels_dir, out, fn):
    """A prediction folder whose masks are fn(label mask, frame)."""
    labels = LabelSet.open(labels_dir)
    (out / "masks").mkdir(parents=True)
    for f in labels.frames:
        cv2.imwrite(str(out / "masks" / f"{f:06d}.png"), fn(labels.mask(f), f).astype(np.uint8) * 255)
    return out


def test_paper_f1_formula():
    assert score.paper_f1(0, 0, 0) == 1.0  # empty label, empty prediction
    assert score.paper_f1(0, 1, 0) == pytest.approx(0.0, abs=1e-5)  # empty label, one false pixel
    assert score.paper_f1(30, 10, 20) == pytest.approx(60 / 90)


def test_frame_counts_at_native_and_paper_resolution():
    label = np.zeros((8, 8), bool)
    label[:4] = True  # 32 px
    pred = np.zeros((8, 8), bool)
    pred[2:6] = True  # 16 TP, 16 FP, 16 FN
    native = score.score_frame(label, pred, 0, None)
    assert (native.tp, native.fp, native.fn) == (16, 16, 16) and native.f1 == pytest.approx(0.5)
    paper = score.score_frame(label, pred, 0, 1024)  # counts scale by (1024/8)^2, F1 unchanged
    assert paper.tp == 16 * 128**2 and paper.f1 == pytest.approx(0.5)
    assert native.change_score == 0.5


def test_perfect_and_shifted_predictions(video_pair, tmp_path):
    labels = video_pair / "gt"
    perfect = score.main(video_pair, _predict(labels, tmp_path / "perfect", lambda m, f: m))
    o = perfect["overall"]
    assert o["f1"] == pytest.approx(1.0) and o["iou"] == 1.0 and o["precision"] == 1.0 and o["recall"] == 1.0
    if perfect["pairs"][0]["empty_label_frames"]:
        assert o["false_alarm_rate"] == 0.0
    meta = json.loads((video_pair / "meta.json").read_text())
    assert perfect["pairs"][0]["video_length"] == meta["recordings"]["query"]["frames"]
    shifted = score.main(video_pair, _predict(labels, tmp_path / "shifted", lambda m, f: np.roll(m, 6, 1)))
    assert shifted["overall"]["f1"] < 0.95
    empty = score.main(video_pair, _predict(labels, tmp_path / "empty", lambda m, f: np.zeros_like(m)))
    n = perfect["pairs"][0]
    frac_empty = n["empty_label_frames"] / n["frames"]
    assert empty["overall"]["f1"] == pytest.approx(frac_empty, abs=1e-4)  # only empty-label frames score 1
    assert empty["overall"]["recall"] == 0.0


def test_false_alarms_and_flag_hit_rate(video_pair, tmp_path):
    labels = video_pair / "gt"
    ls = LabelSet.open(labels)
    assert any(not ls.mask(f).any() for f in ls.frames) and any(ls.mask(f).any() for f in ls.frames)

    def everywhere(m, f):
        out = m.copy()
        out[:20, :20] = True  # a false blob in every frame
        return out
    r = score.main(video_pair, _predict(labels, tmp_path / "fa", everywhere))
    pair = r["pairs"][0]
    assert pair["false_alarm_rate"] == 1.0
    assert pair["flagged_frames"] == pair["frames"]
    assert pair["flag_hit_rate"] == pytest.approx(1 - pair["empty_label_frames"] / pair["frames"])


def test_mismatched_frames_and_sizes_are_clear_errors(video_pair, tmp_path, capsys):
    labels = video_pair / "gt"
    pred = _predict(labels, tmp_path / "p", lambda m, f: m)
    cv2.imwrite(str(pred / "masks" / "099999.png"), np.zeros((240, 320), np.uint8))
    with pytest.raises(InputError, match="frames the labels .* lack"):
        score.main(labels, pred)
    (pred / "masks" / "099999.png").unlink()
    cv2.imwrite(str(pred / "masks" / "000001.png"), np.zeros((100, 100), np.uint8))
    with pytest.raises(InputError, match="predict at the labels' resolution"):
        score.main(labels, pred)
    assert cli(["score", "--labels", str(tmp_path / "nowhere"), "--pred", str(pred)]) == 2
    assert "nowhere" in capsys.readouterr().err


def test_cli_scores_a_folder_of_pairs(video_pair, tmp_path, capsys):
    root = tmp_path / "data"
    shutil.copytree(video_pair, root / video_pair.name)
    _predict(root / video_pair.name / "gt", tmp_path / "preds" / video_pair.name, lambda m, f: m)
    assert cli(["score", "--labels", str(root), "--pred", str(tmp_path / "preds")]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert "overall" in "\n".join(out[:-1])
    result = json.loads(out[-1])
    assert result["overall"]["f1"] == pytest.approx(1.0) and result["resolution"] == 1024
    assert any(k.startswith("video_length") for k in result["strata"])
