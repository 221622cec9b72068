"""``annotate score``: change predictions against labels (``annotate pair``'s or the generator's).

Frame-wise F1 exactly as the paper's public code defines it: per frame
``(2TP + ε) / (2TP + FP + FN + ε)`` with ε = 1e-6 on masks positive where > 0, both resized to
1024² (nearest), averaged over the frames of a pair, then over pairs; a frame with empty label and
empty prediction scores 1, an empty label with any false positive ≈ 0. Also per frame IoU, pooled
precision / recall per pair, the false-alarm rate on empty-label frames, a frame-level change
score (the share of the frame predicted changed) and the hit rate of frames it flags.

A prediction folder holds ``masks/<frame>.png`` (binary, > 0 = change, named as the labels'
frames) and optionally ``predictions.json``; it may cover a subset of the labelled frames (e.g.
keyframes), never frames the labels lack.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from annotator.errors import InputError
from annotator.io.labels import LabelSet, frame_name
from annotator.io.recording import fingerprint
from annotator.io.pairs import read_meta

EPS = 1e-6
PAPER_RESOLUTION = 1024
MIN_RESOLUTION = 256
LENGTH_BINS = ((0, 900, "low (<900 frames)"), (900, 1501, "mid (900-1500)"), (1501, 10**9, "high (>1500)"))
CHANGE_BINS = ((0, 5, "low (<5 changes)"), (5, 16, "mid (5-15)"), (16, 10**6, "high (>15)"))


@dataclass
class FrameScore:
    frame: int
    f1: float
    iou: float
    tp: int
    fp: int
    fn: int
    label_empty: bool
    change_score: float  # share of the frame predicted changed, at native resolution


def paper_f1(tp: int, fp: int, fn: int) -> float:
    return (2 * tp + EPS) / (2 * tp + fp + fn + EPS)


def _read_mask(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"{path}: missing or unreadable prediction mask")
    return (img if img.ndim == 2 else img[..., 0]) > 0


def prediction_frames(pred_dir: Path) -> list[int]:
    masks = pred_dir / "masks"
    if not masks.is_dir():
        raise InputError(f"{pred_dir}: not a prediction folder (no masks/); pass what 'annotate predict' wrote")
    try:
        return sorted(int(p.stem) for p in masks.glob("*.png"))
    except ValueError:
        raise InputError(f"{masks}: mask files must be named by frame number (000123.png)") from None


def score_frame(label: np.ndarray, pred: np.ndarray, frame: int, resolution: int | None) -> FrameScore:
    change = float(pred.mean())
    if resolution:
        size = (resolution, resolution)
        label = cv2.resize(label.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0
        pred = cv2.resize(pred.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0
    tp = int(np.count_nonzero(label & pred))
    fp = int(np.count_nonzero(~label & pred))
    fn = int(np.count_nonzero(label & ~pred))
    union = tp + fp + fn
    return FrameScore(frame, paper_f1(tp, fp, fn), tp / union if union else 1.0, tp, fp, fn, not label.any(), change)


def _labels_query(labels_dir: Path, labels: LabelSet) -> str | None:
    """The fingerprint of the query recording the labels belong to, where it is known."""
    if labels.index.get("query_fingerprint"):
        return labels.index["query_fingerprint"]
    meta_path = labels_dir.parent / "meta.json"
    if labels_dir.name == "gt" and meta_path.is_file():
        query = labels_dir.parent / read_meta(labels_dir.parent)["recordings"]["query"]["path"]
        return fingerprint(query) if query.exists() else None
    return None


def _predictions_query(pred_dir: Path) -> tuple[str | None, str]:
    """(fingerprint, path as written) of the query recording a prediction folder was made from."""
    path = pred_dir / "predictions.json"
    if not path.is_file():
        return None, ""
    try:
        summary = json.loads(path.read_text())
    except ValueError:
        raise InputError(f"{path}: malformed predictions.json; predict again") from None
    query = summary.get("query", "")
    if summary.get("query_fingerprint"):
        return summary["query_fingerprint"], query
    return (fingerprint(query) if query and Path(query).exists() else None), query


def check_same_query(labels_dir: Path, labels: LabelSet, pred_dir: Path) -> bool | None:
    """True when the predictions were made from the labels' query recording, None when it cannot
    be told; a mismatch (e.g. swapped pairs) is refused."""
    theirs, query = _predictions_query(pred_dir)
    ours = _labels_query(labels_dir, labels) if theirs else None
    if theirs is None or ours is None:
        return None
    if theirs != ours:
        raise InputError(f"{pred_dir}: predicted from the query recording {query}, which is not the query of the "
                         f"labels in {labels_dir}; score each prediction folder against its own pair's labels")
    return True


def score_pair(labels_dir: Path, pred_dir: Path, resolution: int | None = PAPER_RESOLUTION,
               flag_threshold: float = 0.005) -> dict:
    labels = LabelSet.open(labels_dir)
    same_query = check_same_query(labels_dir, labels, pred_dir)
    frames = prediction_frames(pred_dir)
    if not frames:
        raise InputError(f"{pred_dir}/masks: no prediction masks")
    missing = sorted(set(frames) - set(labels.frames))
    if missing:
        raise InputError(f"{pred_dir}: predictions for frames the labels in {labels_dir} lack "
                         f"({', '.join(map(str, missing[:5]))}{' ...' if len(missing) > 5 else ''}); "
                         "score against the labels of the same query recording")
    scores = []
    for f in frames:
        pred = _read_mask(pred_dir / "masks" / f"{frame_name(f)}.png")
        if pred.shape[::-1] != tuple(labels.size):
            raise InputError(f"{pred_dir}/masks/{frame_name(f)}.png: size {pred.shape[1]}x{pred.shape[0]}, the labels "
                             f"are {labels.size[0]}x{labels.size[1]}; predict at the labels' resolution")
        scores.append(score_frame(labels.mask(f), pred, f, resolution))
    tp, fp, fn = (sum(getattr(s, k) for s in scores) for k in ("tp", "fp", "fn"))
    empty = [s for s in scores if s.label_empty]
    flagged = [s for s in scores if s.change_score > flag_threshold]
    changed = [s for s in scores if not s.label_empty]
    meta = _pair_meta(labels_dir, labels)
    return {"biased": _biased(labels, pred_dir),
        "labels": str(labels_dir), "pred": str(pred_dir), "frames": len(scores),
        "labelled_frames": len(labels.frames), "scored_frames": frames, "same_query_recording": same_query,
        "f1": float(np.mean([s.f1 for s in scores])), "iou": float(np.mean([s.iou for s in scores])),
        "precision": tp / (tp + fp) if tp + fp else 1.0, "recall": tp / (tp + fn) if tp + fn else 1.0,
        "false_alarm_rate": float(np.mean([s.fp > 0 for s in empty])) if empty else None,
        "empty_label_frames": len(empty),
        "flagged_frames": len(flagged),
        "flag_hit_rate": float(np.mean([not s.label_empty for s in flagged])) if flagged else None,
        "changed_frames_flagged": (float(np.mean([s.change_score > flag_threshold for s in changed]))
                                   if changed else None),
        "video_length": meta.get("length"), "changes": meta.get("changes"),
        "frame_scores": [{"frame": s.frame, "f1": round(s.f1, 6), "iou": round(s.iou, 6),
                          "change_score": round(s.change_score, 6), "label_empty": s.label_empty} for s in scores],
    }


def _biased(labels: LabelSet, pred_dir: Path) -> str | None:
    """Why the score is biased toward the model, when the labels were made with its own proposals."""
    if not (pred_dir / "predictions.json").is_file():
        return None
    used = [o for o in labels.index.get("objects", {}).values() if o.get("source", "").startswith("proposal (vscdnet")]
    model = (labels.index.get("proposals") or {}).get("model")
    return (f"the labels hold {len(used)} object(s) proposed by VSCDNet ({model}); scoring VSCDNet against them is "
            "biased toward the model") if used else None


def _pair_meta(labels_dir: Path, labels: LabelSet) -> dict:
    """Video length and change count: from a generated pair's meta.json, else from what annotate pair
    recorded (the query's length and the labelled objects)."""
    if (labels_dir.parent / "meta.json").is_file():
        meta = read_meta(labels_dir.parent)
        return {"length": meta["recordings"]["query"]["frames"], "changes": meta["changes"]["total"]}
    index = labels.index
    return {"length": index.get("query_frames"), "changes": len(index["objects"]) if "objects" in index else None}


def _pairs(labels_root: Path, pred_root: Path) -> list[tuple[Path, Path]]:
    """One pair (a label folder, or a generated pair with gt/) or a folder of pairs."""
    def label_dir(p: Path) -> Path | None:
        return p if (p / "labels.json").is_file() else (p / "gt") if (p / "gt" / "labels.json").is_file() else None

    if not labels_root.is_dir():
        raise InputError(f"{labels_root}: no such label folder")
    if not pred_root.is_dir():
        raise InputError(f"{pred_root}: no such prediction folder")
    single = label_dir(labels_root)
    if single is not None:
        return [(single, pred_root)]
    pairs = [(label_dir(p), pred_root / p.name) for p in sorted(labels_root.iterdir()) if p.is_dir() and label_dir(p)]
    if not pairs:
        raise InputError(f"{labels_root}: no label folders (labels.json, or <pair>/gt/labels.json)")
    absent = [str(p) for _, p in pairs if not p.is_dir()]
    if absent:
        raise InputError(f"predictions missing for {len(absent)} pair(s), e.g. {absent[0]}; predict every pair first")
    return pairs


def _mean(rows: list[dict], key: str):
    vals = [r[key] for r in rows if r[key] is not None]
    return float(np.mean(vals)) if vals else None


def _summary(rows: list[dict]) -> dict:
    return {k: _mean(rows, k) for k in ("f1", "iou", "precision", "recall", "false_alarm_rate", "flag_hit_rate")} | \
        {"pairs": len(rows)}


def main(labels_root: Path, pred_root: Path, resolution: int | None = PAPER_RESOLUTION,
         flag_threshold: float = 0.005) -> dict:
    """Score one pair or a folder of pairs (predictions named as the pairs)."""
    return score_set(_pairs(Path(labels_root), Path(pred_root)), resolution, flag_threshold)


def score_set(pairs: list[tuple[Path, Path]], resolution: int | None = PAPER_RESOLUTION,
              flag_threshold: float = 0.005) -> dict:
    """Every (labels, predictions) pair scored, their mean, and the paper's strata (video length, changes)."""
    if resolution is not None and resolution < MIN_RESOLUTION:
        raise InputError(f"resolution {resolution}: below {MIN_RESOLUTION} the masks collapse and F1 means nothing; "
                         f"score at {PAPER_RESOLUTION} (the paper's) or natively")
    if not 0 <= flag_threshold < 1:
        raise InputError(f"flag threshold {flag_threshold}: a share of the frame, 0 <= t < 1")
    rows = [score_pair(lab, pred, resolution, flag_threshold) for lab, pred in pairs]
    strata = {}
    for key, bins in (("video_length", LENGTH_BINS), ("changes", CHANGE_BINS)):
        for lo, hi, name in bins:
            sel = [r for r in rows if r[key] is not None and lo <= r[key] < hi]
            if sel:
                strata[f"{key}: {name}"] = _summary(sel)
    return {"resolution": resolution or "native", "overall": _summary(rows), "strata": strata, "pairs": rows}


def _ranges(frames: list[int]) -> str:
    """[0, 1, 2, 5, 9, 10] → '0-2, 5, 9-10' (at most 8 runs shown)."""
    runs = []
    for f in frames:
        if runs and f == runs[-1][1] + 1:
            runs[-1][1] = f
        else:
            runs.append([f, f])
    text = ", ".join(f"{a}-{b}" if b > a else f"{a}" for a, b in runs[:8])
    return text + (f", ... ({len(runs) - 8} more runs)" if len(runs) > 8 else "")


def table(result: dict) -> str:
    """A plain-text table for people."""
    def fmt(v):
        return "   -  " if v is None else f"{v:6.3f}"

    lines = [f"{'pair':40s} {'frames':>6s}  {'F1':>6s} {'IoU':>6s} {'prec':>6s} {'rec':>6s} {'FA':>6s} {'hit':>6s}"]
    for r in result["pairs"]:
        name = Path(r["labels"]).parent.name if Path(r["labels"]).name in ("gt", "labels") else Path(r["labels"]).name
        lines.append(f"{name[:40]:40s} {r['frames']:6d}  {fmt(r['f1'])} {fmt(r['iou'])} {fmt(r['precision'])} "
                     f"{fmt(r['recall'])} {fmt(r['false_alarm_rate'])} {fmt(r['flag_hit_rate'])}")
    for r in result["pairs"]:
        if r["frames"] < r["labelled_frames"]:
            lines.append(f"  {Path(r['pred']).name}: scored the {r['frames']} of {r['labelled_frames']} labelled "
                         f"frames that have predictions (frames {_ranges(r['scored_frames'])})")
    for r in result["pairs"]:
        if r["biased"]:
            lines.append(f"  note ({Path(r['labels']).parent.name}): {r['biased']}")
    o = result["overall"]
    lines.append(f"{'overall (mean over pairs)':40s} {o['pairs']:6d}  {fmt(o['f1'])} {fmt(o['iou'])} "
                 f"{fmt(o['precision'])} {fmt(o['recall'])} {fmt(o['false_alarm_rate'])} {fmt(o['flag_hit_rate'])}")
    for name, s in result["strata"].items():
        lines.append(f"  {name:38s} {s['pairs']:6d}  {fmt(s['f1'])} {fmt(s['iou'])} {fmt(s['precision'])} "
                     f"{fmt(s['recall'])} {fmt(s['false_alarm_rate'])} {fmt(s['flag_hit_rate'])}")
    return "\n".join(lines)
