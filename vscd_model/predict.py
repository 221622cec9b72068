"""Stage: predict change masks for a reference/query pair of recordings (``annotate predict``).

Writes, for every query keyframe, ``OUT/prob/<frame>.png`` (probability × 255) and
``OUT/masks/<frame>.png`` (0/255: thresholded, regions under the minimum size dropped, both as
chosen on validation and stored in model.json; the layout ``annotate score --pred`` reads), and
``OUT/predictions.json`` (keyframes, best-matched reference frame, candidates, how many of them the
prior flow aligned by a homography — none: the least trustworthy masks —, changed share). With
``all_frames`` every other query frame is predicted from its nearest query keyframe's
candidates. The folder is written under a temporary name and renamed when complete."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from annotator.errors import InputError
from annotator.ingest import keyframes_within
from annotator.io.atomic import atomic_dir, check_replaceable, write_image, write_json
from annotator.io.labels import frame_name
from annotator.io.recording import fingerprint, open_recording
from vscd_model.build import load_model, mask_settings
from vscd_model.postprocess import binarize
from vscd_model.predictor import VSCDPredictor

confs = {"default": {"keyframes": 32, "threshold": None, "min_area": None, "chunk": 4, "all_frames_batch": 16,
                     "precision": "auto"}}
# threshold / min_area None: the model's own, chosen on validation (model.json)


@dataclass
class PairPrediction:
    query_frames: list[int]
    ref_frames: list[int]
    probs: np.ndarray   # (len(query_frames), H, W)
    best_ref: list[int]
    candidates: list[list[int]]
    aligned: list[int] | None  # per query keyframe: candidates the prior aligned by a homography (None: no prior)


def read_keyframes(path: Path, count: int, frames: list[int] | None = None) -> tuple[list[int], list[np.ndarray]]:
    """Keyframe indices (the paper's rule over ``frames`` or all frames) and their images."""
    rec = open_recording(path)
    pool = frames if frames is not None else list(range(rec.num_frames))
    if not pool:
        raise InputError(f"{path}: has no frames to predict")
    idx = [pool[i] for i in keyframes_within(len(pool), count)]
    images = dict(rec.frames(sorted(set(idx))))
    return idx, [images[i] for i in idx]


def predict_pair(predictor: VSCDPredictor, ref: Path, query: Path, keyframes: int,
                 progress: bool = True) -> PairPrediction:
    ref_idx, ref_frames = read_keyframes(ref, keyframes)
    q_idx, q_frames = read_keyframes(query, keyframes)
    with tqdm(total=3 * len(q_idx), desc=f"predict {Path(query).name}", disable=not progress, leave=False) as bar:
        pred = predictor.predict(ref_frames, q_frames, bar)
    best = [ref_idx[int(s)] for s in pred.matching.argmax(1)]
    cands = [[ref_idx[s] for s in c] for c in pred.candidates]
    return PairPrediction(q_idx, ref_idx, pred.probs, best, cands, pred.aligned)


def _write_frame(out: Path, frame: int, prob: np.ndarray, threshold: float, min_area: float) -> float:
    write_image(out / "prob" / f"{frame_name(frame)}.png", np.round(prob * 255).astype(np.uint8))
    mask = binarize(prob, threshold, min_area)
    write_image(out / "masks" / f"{frame_name(frame)}.png", mask.astype(np.uint8) * 255)
    return float(mask.mean())


def main(conf: dict, ref: Path, query: Path, out: Path, model: str | Path = "bundled", all_frames: bool = False,
         progress: bool = True, force: bool = False) -> dict:
    """Predict and write ``out`` (replacing only an earlier prediction folder, unless ``force``)."""
    check_replaceable(out, "predict", force)
    net, info = load_model(model)
    threshold, min_area = mask_settings(info)
    threshold = threshold if conf["threshold"] is None else conf["threshold"]
    min_area = min_area if conf["min_area"] is None else conf["min_area"]
    predictor = VSCDPredictor(net, conf["chunk"], conf["precision"])
    pred = predict_pair(predictor, Path(ref), Path(query), conf["keyframes"], progress=progress)
    rows = {}
    with atomic_dir(Path(out), "predict", force) as tmp:
        (tmp / "prob").mkdir()
        (tmp / "masks").mkdir()
        aligned = pred.aligned or [None] * len(pred.query_frames)
        for f, p, b, c, a in zip(pred.query_frames, pred.probs, pred.best_ref, pred.candidates, aligned):
            rows[f] = {"frame": f, "keyframe": True, "changed_share": _write_frame(tmp, f, p, threshold, min_area),
                       "best_reference_frame": b, "reference_candidates": c, "aligned_candidates": a}
        if all_frames:
            rec = open_recording(Path(query))
            keys = np.array(pred.query_frames)
            others = [f for f in range(rec.num_frames) if f not in rows]
            batch = conf["all_frames_batch"]
            for i in tqdm(range(0, len(others), batch), desc="other query frames", disable=not progress):
                chunk = others[i:i + batch]
                images = dict(rec.frames(chunk))
                nearest = [int(np.abs(keys - f).argmin()) for f in chunk]
                probs = predictor.predict_from_keyframes([images[f] for f in chunk], nearest)
                for f, k, p in zip(chunk, nearest, probs):
                    rows[f] = {"frame": f, "keyframe": False, "from_keyframe": int(keys[k]),
                               "changed_share": _write_frame(tmp, f, p, threshold, min_area)}
        summary = {"model": str(model), "model_card": info.get("model"), "reference": str(ref), "query": str(query),
                   "query_fingerprint": fingerprint(query),
                   "keyframes": conf["keyframes"], "threshold": threshold, "min_area": min_area,
                   "reference_keyframes": pred.ref_frames, "query_keyframes": pred.query_frames,
                   "frames": [rows[f] for f in sorted(rows)]}
        write_json(tmp / "predictions.json", summary)
    return summary
