"""``annotate eval propagation``: the tool's own propagation through real videos with a mask on every frame.

Protocol (DAVIS 2016's semi-supervised setting, with a box instead of the first mask): the box of the first
frame's mask is the one prompt; the tool ingests the video (its working size), extracts its features and
propagates the object through it exactly as ``annotate pair`` does (``label.propagate``, the segmenter's masks
refined). Region similarity J is the IoU of each frame's mask with the true one at the video's own size, the
first frame left out (the DAVIS convention; a frame where both are empty counts 1); J of a video is its mean,
and the figure is the mean over videos. Overlays (true outline green, the tool's mask red) show where a track
drifted or stopped.
"""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from annotator import ingest
from annotator.boxes import box_of
from annotator.errors import InputError
from annotator.io import real_photos
from annotator.io.atomic import write_image
from annotator.label import propagate
from annotator.label.prompts import FramePrompt, ObjectPrompt
from annotator.matching import chain, features
from annotator.metrics import iou
from annotator.segment.predictor import Predictor


def region_similarity(pred: np.ndarray, gt: np.ndarray) -> float:
    """J of one frame: IoU, 1 where both masks are empty."""
    return 1.0 if not pred.any() and not gt.any() else iou(pred, gt)


def _overlay(rgb: np.ndarray, pred: np.ndarray, gt: np.ndarray, text: str) -> np.ndarray:
    vis = rgb.astype(np.float32)
    vis[pred] = 0.5 * vis[pred] + 0.5 * np.array([255, 0, 0])
    vis = np.ascontiguousarray(vis.astype(np.uint8))
    contours, _ = cv2.findContours(gt.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(vis, contours, -1, (0, 255, 0), 2)
    cv2.putText(vis, text, (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 0), 2)
    return vis


def evaluate_video(conf: dict, predictor: Predictor, root: Path, video: str, work: Path,
                   overlays: Path | None = None, overlay_every: int = 10, progress: bool = True) -> dict:
    """J of one DAVIS video (``root/JPEGImages/<video>``); ``work`` holds its ingested frames and features (reused
    on a rerun)."""
    frame_paths, mask_paths = real_photos.davis_video(root, video)
    gts = [real_photos.read_mask(p) for p in mask_paths]
    frames = ingest.main(chain.confs["default"]["ingest"], root / "JPEGImages" / video, work, name=video,
                         progress=False)
    t = time.perf_counter()
    feats = features.main(chain.confs["default"]["features"], frames, work, progress=False)
    feature_seconds = time.perf_counter() - t  # shared with the matching in ``annotate pair`` (0 when cached)
    obj = ObjectPrompt(1, "appeared", "query", (FramePrompt(frames.source_indices[0], box_of(gts[0])),),
                       label=video)
    t = time.perf_counter()
    (track,) = propagate.propagate(conf, predictor, frames, feats, [obj], progress)
    seconds = time.perf_counter() - t
    h, w = gts[0].shape
    per_frame = []
    for f, gt in enumerate(gts):
        mask = track.masks.get(f)
        pred = np.zeros_like(gt) if mask is None else \
            cv2.resize(mask.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0
        per_frame.append(region_similarity(pred, gt))
        if overlays is not None and (f % overlay_every == 0 or f == len(gts) - 1):
            rgb = cv2.imread(str(frame_paths[f]))[..., ::-1]
            text = f"{video} {f}: J {per_frame[-1]:.2f}"
            write_image(overlays / video / f"{f:05d}.png", _overlay(rgb, pred, gt, text))
    return {"video": video, "frames": len(gts), "J": round(float(np.mean(per_frame[1:])), 4),
            "J_per_frame": [round(j, 3) for j in per_frame], "frames_tracked": len(track.masks),
            "stops": track.stops, "seconds": round(seconds, 2), "fps": round(len(gts) / seconds, 2),
            "feature_seconds": round(feature_seconds, 2),
            "size": [w, h], "working_size": list(frames.size),
            "held_out": video in real_photos.DAVIS_HELD_OUT}


def main(conf: dict, model: str, root: Path, work: Path, videos: list[str] | None = None,
         overlays: Path | None = None, progress: bool = True) -> dict:
    """J of each video of a DAVIS folder (all, or ``videos``) and their mean."""
    names = real_photos.davis_videos(root)
    chosen = videos or names
    unknown = sorted(set(chosen) - set(names))
    if unknown:
        raise InputError(f"--videos: {', '.join(unknown)} not in {root / 'JPEGImages'} "
                                   f"(it has {', '.join(names)})")
    predictor = Predictor(model, restrict=conf["restrict_masks"], refine=False)
    rows = [evaluate_video(conf, predictor, root, v, work, overlays, progress=False)
            for v in tqdm(chosen, desc="propagate videos", disable=not progress)]
    held = [r["J"] for r in rows if r["held_out"]]
    return {"model": model, "videos": rows, "J_mean": round(float(np.mean([r["J"] for r in rows])), 4),
            "J_mean_held_out": round(float(np.mean(held)), 4) if held else None,
            "fps": round(sum(r["frames"] for r in rows) / sum(r["seconds"] for r in rows), 2)}


def table(result: dict) -> str:
    lines = [f"{'video':<22} {'J':>6} {'tracked':>8} {'fps':>6}  where it stopped"]
    for r in result["videos"]:
        mark = "*" if r["held_out"] else " "
        lines.append(f"{r['video'] + mark:<22} {r['J']:>6.3f} {r['frames_tracked']:>3}/{r['frames']:<4} "
                     f"{r['fps']:>6.2f}  {'; '.join(r['stops']) or '-'}")
    held = "" if result["J_mean_held_out"] is None else f"; held out of the segmenter's training (*): " \
                                                         f"{result['J_mean_held_out']:.3f}"
    lines.append(f"mean J {result['J_mean']:.3f} over {len(result['videos'])} videos{held}; "
                 f"{result['fps']:.2f} frames/s")
    return "\n".join(lines)
