"""``annotate eval segmenter``: prompt quality and latency of a segmenter on held-out frames.

Protocol per visible object (as a person labels): a tight box (single-mask output); one click at
the deepest interior point (the model's answer to clicks alone: the single-mask output for a
project-trained model, else SAM's best multimask output by predicted IoU); three clicks: that click plus two
corrective clicks at the centre of the largest error region, each round fed the previous
low-res mask (SAM's interactive protocol). Optionally the same box protocol on real masks.

The model runs raw; the figures are given after the predictor's post-processing (what users get,
``annotator.segment.prompt_region.postprocess``: the prompt's region, then the boundary refinement
unless ``refine`` is off) and, for the box, also raw, with the share of the raw mask
outside the box (+5 %): the leak the post-processing hides and training must remove. With
``distractors``, each object is first copied (its own pixels) to the far corner of the frame — a
same-coloured thing away from the prompt, the reproduction of the real-desk leak.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from annotator.boxes import corners
from annotator.errors import InputError
from annotator.io import real_photos
from annotator.io.atomic import write_image
from annotator.metrics import iou
from annotator.segment import data, prompt_region, real_data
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


def with_distractor(rgb: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``rgb`` with a copy of the masked object's pixels moved to the frame corner farthest from it
    (clipped to the frame); the object's own pixels are untouched, so its mask stays the truth."""
    h, w = mask.shape
    x0, y0, x1, y1 = corners(mask).astype(int)
    frame_corners = [(0, 0), (w - 1 - (x1 - x0), 0), (0, h - 1 - (y1 - y0)), (w - 1 - (x1 - x0), h - 1 - (y1 - y0))]
    dx, dy = max(((cx - x0, cy - y0) for cx, cy in frame_corners), key=lambda d: d[0] ** 2 + d[1] ** 2)
    ys, xs = np.nonzero(mask)
    ty, tx = ys + dy, xs + dx
    ok = (ty >= 0) & (ty < h) & (tx >= 0) & (tx < w)
    ok &= ~mask[np.clip(ty, 0, h - 1), np.clip(tx, 0, w - 1)]  # never over the object itself
    out = rgb.copy()
    out[ty[ok], tx[ok]] = rgb[ys[ok], xs[ok]]
    return out


def evaluate_object(predictor: Predictor, gt: np.ndarray, image: np.ndarray | None) -> tuple[dict[str, float],
                                                                                       list[float]]:
    """For one object of the current image (``predictor`` raw, ``restrict=False``): IoU of the three
    prompt protocols after post-processing (refined on ``image``, the current image, unless None), the raw
    box IoU and the raw box mask's share outside the box; and the seconds each prompt took (prediction and
    post-processing)."""
    seconds = []

    def predict(points=None, labels=None, box=None, **kw):
        t = time.perf_counter()
        res = predictor.predict(point_coords=points, point_labels=labels, box=box, **kw)
        masks = [prompt_region.postprocess(m, box, points, labels, image) for m in res.masks]
        seconds.append(time.perf_counter() - t)
        return res, masks

    box = corners(gt)
    raw, (cut,) = predict(box=box, multimask_output=False)
    out = {"box": iou(cut, gt), "box_raw": iou(raw.masks[0], gt),
           "outside_box": prompt_region.outside_box_share(raw.masks[0], box)}
    clicks = [data.central_click(gt)]
    labels = [1]
    first, masks = predict(np.array(clicks), np.array(labels), multimask_output=predictor.multimask_for())
    pred, low = masks[first.best], first.low_res[first.best]
    out["click1"] = iou(pred, gt)
    for _ in range(2):
        corr = data.corrective_click(pred, gt)
        if corr is None:
            break
        clicks.append(corr[0])
        labels.append(corr[1])
        nxt, (pred,) = predict(np.array(clicks), np.array(labels), mask_input=low, multimask_output=False)
        low = nxt.low_res[0]
    out["click3"] = iou(pred, gt)
    return out, seconds


def _summary(scores: dict[str, list[float]]) -> dict:
    out = {f"{k}_iou": round(float(np.mean(scores[k])), 4) for k in ("box", "box_raw", "click1", "click3")}
    leak = np.array(scores["outside_box"])
    out.update(outside_box_mean=round(float(leak.mean()), 4), outside_box_worst=round(float(leak.max()), 4))
    return out


def evaluate_synthetic(model: str, seed: int, pairs: int, preset: str, per_recording: int = 4,
                       progress: bool = True, distractors: bool = False, refine: bool = True) -> dict:
    _check_held_out(model, seed, pairs)
    predictor = Predictor(model, restrict=False)
    frames = data.render_frames(seed, pairs, preset, per_recording, progress)
    scores: dict[str, list[float]] = {}
    embed_s, prompt_s = [], []
    for f in tqdm(frames, desc="evaluate", disable=not progress):
        ids = [i for i in data.segmentable_ids(f.instance) if i < 1000]  # the small objects
        for k, obj in enumerate(ids):
            gt = f.instance == obj
            if k == 0 or distractors:
                t = time.perf_counter()
                image = with_distractor(f.rgb, gt) if distractors else f.rgb
                predictor.set_image(image)
                embed_s.append(time.perf_counter() - t)
            res, seconds = evaluate_object(predictor, gt, image if refine else None)
            prompt_s += seconds
            for name, v in res.items():
                scores.setdefault(name, []).append(v)
    if not scores:
        raise InputError("no objects to evaluate in the generated frames; use more --pairs")
    return {"model": str(model), "adapter": predictor.model.name, "preset": preset, "seed": seed, "pairs": pairs,
            "distractors": distractors, "refine": refine, "frames": len(frames), "objects": len(scores["box"]),
            **_summary(scores),
            "embed_ms": round(1000 * float(np.mean(embed_s)), 1),
            "prompt_ms": round(1000 * float(np.mean(prompt_s)), 1)}


@dataclass
class BoxSample:
    """One real object to prompt: its image, true mask and box (x0, y0, x1, y1, pixels)."""

    name: str
    rgb: np.ndarray
    gt: np.ndarray
    box: np.ndarray


def _box_prompts(model: str, samples: Iterable[BoxSample], overlays: Path | None, distractors: bool = False,
                 refine: bool = True) -> dict:
    """Box prompts on real masks: IoU after the post-processing and raw, the raw mask's share outside the box,
    latencies; overlays for a look (true outline green, mask red, cut by the post-processing magenta)."""
    predictor = Predictor(model, restrict=False)
    rows, embed_s, prompt_s, size = [], [], [], None
    for sample in samples:
        rgb, gt, box = sample.rgb, sample.gt, sample.box
        if distractors:
            rgb = with_distractor(rgb, gt)
        t = time.perf_counter()
        predictor.set_image(rgb)
        embed_s.append(time.perf_counter() - t)
        t = time.perf_counter()
        raw = predictor.predict(box=box, multimask_output=False).masks[0]
        pred = prompt_region.postprocess(raw, box, image=rgb if refine else None)
        prompt_s.append(time.perf_counter() - t)
        rows.append({"object": sample.name, "box_iou": round(iou(pred, gt), 4), "box_raw_iou": round(iou(raw, gt), 4),
                     "outside_box": round(prompt_region.outside_box_share(raw, box), 4)})
        size = list(rgb.shape[1::-1])
        if overlays is not None:
            overlays.mkdir(parents=True, exist_ok=True)
            vis = rgb.astype(np.float32)
            vis[pred] = 0.5 * vis[pred] + 0.5 * np.array([255, 0, 0])
            vis[raw & ~pred] = 0.5 * vis[raw & ~pred] + 0.5 * np.array([255, 0, 255])  # cut by post-processing
            cnt, _ = cv2.findContours(gt.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            vis = np.ascontiguousarray(vis.astype(np.uint8))
            cv2.drawContours(vis, cnt, -1, (0, 255, 0), 1)
            x0, y0, x1, y1 = (int(round(v)) for v in box)
            cv2.rectangle(vis, (x0, y0), (x1, y1), (255, 255, 0), 1)
            suffix = "_distractor" if distractors else ""
            write_image(overlays / f"{sample.name.replace('/', '_')}{suffix}.png", vis)
    if not rows:
        raise InputError("no objects to evaluate in the real images")
    leak = [r["outside_box"] for r in rows]
    return {"objects": rows, "box_iou_mean": round(float(np.mean([r["box_iou"] for r in rows])), 4),
            "box_raw_iou_mean": round(float(np.mean([r["box_raw_iou"] for r in rows])), 4),
            "box_iou_min": round(float(min(r["box_iou"] for r in rows)), 4),
            "outside_box_mean": round(float(np.mean(leak)), 4), "outside_box_worst": round(float(max(leak)), 4),
            "size": size, "embed_ms": round(1000 * float(np.mean(embed_s)), 1),
            "prompt_ms": round(1000 * float(np.mean(prompt_s)), 1)}


def evaluate_real(model: str, objects_json: Path, images_root: Path, overlays: Path | None,
                  distractors: bool = False, refine: bool = True) -> dict:
    """Box prompts on real masks (e.g. ../shared/data/real/obchange_masks); overlays for a look."""
    meta = json.loads(objects_json.read_text())

    def samples():
        for obj in meta["objects"]:
            img_path = images_root / obj["room"] / obj["scene"] / obj["frame"]
            bgr = cv2.imread(str(img_path))
            gt = cv2.imread(str(objects_json.parent / obj["mask"]), cv2.IMREAD_GRAYSCALE)
            if bgr is None or gt is None:
                raise InputError(f"{img_path if bgr is None else obj['mask']}: missing or unreadable")
            name = f"{obj['room']}/{obj['scene']}/{obj['frame']}/{obj['object']}"
            yield BoxSample(name, bgr[..., ::-1].copy(), gt > 127, np.array(obj["box_xyxy"], np.float32))

    return _box_prompts(model, samples(), overlays, distractors, refine)


MIN_PHOTO_OBJECT = 32 * 32  # COCO's "medium and large" objects: the smaller ones are not measured


def evaluate_photos(model: str, root: Path, overlays: Path | None = None, refine: bool = True) -> dict:
    """Box prompts on the real photos held out of the segmenter's training (``root``: a ``real_train`` folder):
    the held-out COCO images' objects of at least 32² px, and the first frame of every DAVIS video (those held
    out marked); the box is the true mask's."""
    coco = root / "coco128_seg"

    def photo_samples():
        for path in real_photos.coco_images(coco, "held-out"):
            frame = real_data.coco_frame(coco, path)
            for k in data.segmentable_ids(frame.instance, MIN_PHOTO_OBJECT):
                gt = frame.instance == k
                yield BoxSample(f"coco/{path.stem}/{k}", frame.rgb, gt, corners(gt) + np.float32([0, 0, 1, 1]))

    def first_frames():
        davis = root / "davis2016"
        for video in real_photos.davis_videos(davis):
            frames, masks = real_photos.davis_video(davis, video)
            gt = real_photos.read_mask(masks[0])
            held = "*" if video in real_photos.DAVIS_HELD_OUT else ""
            rgb = cv2.imread(str(frames[0]))[..., ::-1].copy()
            yield BoxSample(f"davis/{video}{held}", rgb, gt, corners(gt) + np.float32([0, 0, 1, 1]))

    out = {}
    for name, samples in (("coco_held_out", photo_samples()), ("davis_first_frames", first_frames())):
        out[name] = _box_prompts(model, samples, overlays and overlays / name, refine=refine)
    return out


def table(result: dict, preset: str, seed: int, pairs: int) -> str:
    setting = ", each object copied to the far corner (distractor)" if result["distractors"] else ""
    setting += "" if result["refine"] else ", boundary refinement off"
    lines = [f"{result['objects']} objects in {result['frames']} frames ({preset}, seeds {seed}..{seed + pairs - 1}"
             f"{setting}), model {result['model']} ({result['adapter']} adapter)",
             f"  box IoU {result['box_iou']:.3f} (raw {result['box_raw_iou']:.3f})   1 click {result['click1_iou']:.3f}"
             f"   3 clicks {result['click3_iou']:.3f}",
             f"  raw box masks outside the box (+5 %): mean {100 * result['outside_box_mean']:.2f} %, worst "
             f"{100 * result['outside_box_worst']:.1f} %",
             f"  latency: {result['embed_ms']:.1f} ms per embedding, {result['prompt_ms']:.1f} ms per prompt"]
    for name, what in (("coco_held_out", "real photos held out (COCO, objects >= 32^2 px)"),
                       ("davis_first_frames", "DAVIS first frames (* held out)")):
        if name in result:
            r = result[name]
            lines.append(f"  {what}: {len(r['objects'])} objects, box IoU mean {r['box_iou_mean']:.3f} (raw "
                         f"{r['box_raw_iou_mean']:.3f}), lowest {r['box_iou_min']:.3f}")
            if name == "davis_first_frames":
                lines += [f"    {row['object']}: {row['box_iou']:.3f}" for row in r["objects"]]
    real = result.get("real")
    if real:
        lines.append(f"  real: box IoU mean {real['box_iou_mean']:.3f} (raw {real['box_raw_iou_mean']:.3f}), lowest "
                     f"{real['box_iou_min']:.3f}; raw masks outside the box: mean {100 * real['outside_box_mean']:.2f} "
                     f"%, worst {100 * real['outside_box_worst']:.1f} %; at {real['size'][0]}x{real['size'][1]} "
                     f"{real['embed_ms']:.1f} ms per embedding, {real['prompt_ms']:.1f} ms per prompt")
        lines += [f"    {row['object']}: box IoU {row['box_iou']:.3f} (raw {row['box_raw_iou']:.3f}, "
                  f"{100 * row['outside_box']:.1f} % outside)" for row in real["objects"]]
    return "\n".join(lines)
