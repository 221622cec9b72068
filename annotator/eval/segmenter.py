"""``annotate eval segmenter``: prompt quality and latency of a segmenter on held-out frames.

Protocol per visible object (as a person labels): a tight box (single-mask output); one click at
the deepest interior point (multimask, best by predicted IoU); three clicks: that click plus two
corrective clicks at the centre of the largest error region, each round fed the previous
low-res mask (SAM's interactive protocol). Optionally the same box protocol on real masks.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from annotator.errors import InputError
from annotator.io.atomic import write_image
from annotator.metrics import iou
from annotator.segment import data
from annotator.segment.onnx_models import BUNDLED_DIR
from annotator.segment.predictor import Predictor
from annotator.synth import splits


def _check_held_out(model: str, seed: int, pairs: int) -> None:
    """Refuse to evaluate a project-trained model on the seeds it was trained or validated on."""
    card = (BUNDLED_DIR if model == "bundled" else Path(model)) / "model.json"
    if not card.is_file():
        return
    splits.check_held_out(splits.PairSet("the evaluated frames", seed, pairs, one_per_seed=True),
                          json.loads(card.read_text()))


def evaluate_object(predictor: Predictor, gt: np.ndarray) -> tuple[dict[str, float], list[float]]:
    """IoU of the three prompt protocols for one object of the current image, and the seconds
    each predict call took."""
    seconds = []

    def predict(**kw):
        t = time.perf_counter()
        res = predictor.predict(**kw)
        seconds.append(time.perf_counter() - t)
        return res

    box = data.bbox(gt)
    out = {"box": iou(predict(box=box, multimask_output=False).masks[0], gt)}
    clicks = [data.central_click(gt)]
    labels = [1]
    first = predict(point_coords=np.array(clicks), point_labels=np.array(labels))
    pred, low = first.masks[first.best], first.low_res[first.best]
    out["click1"] = iou(pred, gt)
    for _ in range(2):
        corr = data.corrective_click(pred, gt)
        if corr is None:
            break
        clicks.append(corr[0])
        labels.append(corr[1])
        nxt = predict(point_coords=np.array(clicks), point_labels=np.array(labels), mask_input=low,
                      multimask_output=False)
        pred, low = nxt.masks[0], nxt.low_res[0]
    out["click3"] = iou(pred, gt)
    return out, seconds


def evaluate_synthetic(model: str, seed: int, pairs: int, preset: str, per_recording: int = 4,
                       progress: bool = True) -> dict:
    _check_held_out(model, seed, pairs)
    predictor = Predictor(model)
    frames = data.render_frames(seed, pairs, preset, per_recording, progress)
    scores = {"box": [], "click1": [], "click3": []}
    embed_s, prompt_s = [], []
    for f in tqdm(frames, desc="evaluate", disable=not progress):
        ids = [i for i in data.segmentable_ids(f.instance) if i < 1000]  # the small objects
        if not ids:
            continue
        t = time.perf_counter()
        predictor.set_image(f.rgb)
        embed_s.append(time.perf_counter() - t)
        for obj in ids:
            res, seconds = evaluate_object(predictor, f.instance == obj)
            prompt_s += seconds
            for k, v in res.items():
                scores[k].append(v)
    if not scores["box"]:
        raise InputError("no objects to evaluate in the generated frames; use more --pairs")
    return {"model": str(model), "adapter": predictor.model.name, "preset": preset, "seed": seed, "pairs": pairs,
            "frames": len(embed_s), "objects": len(scores["box"]),
            "box_iou": round(float(np.mean(scores["box"])), 4), "click1_iou": round(float(np.mean(scores["click1"])),
                                                                                    4),
            "click3_iou": round(float(np.mean(scores["click3"])), 4),
            "embed_ms": round(1000 * float(np.mean(embed_s)), 1),
            "prompt_ms": round(1000 * float(np.mean(prompt_s)), 1)}


def evaluate_real(model: str, objects_json: Path, images_root: Path, overlays: Path | None) -> dict:
    """Box prompts on real masks (e.g. ../shared/data/real/obchange_masks); overlays for a look."""
    meta = json.loads(objects_json.read_text())
    predictor = Predictor(model)
    rows = []
    for obj in meta["objects"]:
        img_path = images_root / obj["room"] / obj["scene"] / obj["frame"]
        bgr = cv2.imread(str(img_path))
        gt = cv2.imread(str(objects_json.parent / obj["mask"]), cv2.IMREAD_GRAYSCALE)
        if bgr is None or gt is None:
            raise InputError(f"{img_path if bgr is None else obj['mask']}: missing or unreadable")
        rgb = bgr[..., ::-1].copy()
        predictor.set_image(rgb)
        pred = predictor.predict(box=np.array(obj["box_xyxy"], np.float32), multimask_output=False).masks[0]
        rows.append({"object": f"{obj['room']}/{obj['scene']}/{obj['frame']}/{obj['object']}",
                     "box_iou": round(iou(pred, gt > 127), 4)})
        if overlays is not None:
            overlays.mkdir(parents=True, exist_ok=True)
            vis = rgb.astype(np.float32)
            vis[pred] = 0.5 * vis[pred] + 0.5 * np.array([255, 0, 0])
            cnt, _ = cv2.findContours((gt > 127).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            vis = np.ascontiguousarray(vis.astype(np.uint8))
            cv2.drawContours(vis, cnt, -1, (0, 255, 0), 1)
            x0, y0, x1, y1 = obj["box_xyxy"]
            cv2.rectangle(vis, (x0, y0), (x1, y1), (255, 255, 0), 1)
            write_image(overlays / f"{obj['room']}_{obj['frame'][:-4]}_{obj['object']}.png", vis)
    return {"objects": rows, "box_iou_mean": round(float(np.mean([r["box_iou"] for r in rows])), 4)}


def table(result: dict, preset: str, seed: int, pairs: int) -> str:
    lines = [f"{result['objects']} objects in {result['frames']} frames ({preset}, seeds {seed}..{seed + pairs - 1}), "
             f"model {result['model']} ({result['adapter']} adapter)",
             f"  box IoU {result['box_iou']:.3f}   1 click {result['click1_iou']:.3f}   "
             f"3 clicks {result['click3_iou']:.3f}",
             f"  latency: {result['embed_ms']:.1f} ms per embedding, {result['prompt_ms']:.1f} ms per prompt"]
    lines += [f"  real {row['object']}: box IoU {row['box_iou']:.3f}" for row in result.get("real_objects", [])]
    return "\n".join(lines)
