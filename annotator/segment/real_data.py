"""Real photographs with masks for the bundled segmenter: COCO instance polygons and DAVIS video masks
(read by ``annotator.io.real_photos``, which also fixes the held-out part of each source).

Both become ``data.Frame`` records (an RGB image and an instance map), so the crop sampler and the
prompts are the generated frames' own; the training checkpoint is chosen on the held-out part and the
model card reports it.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from annotator.io import real_photos
from annotator.segment.data import Frame


def coco_frame(root: Path, image: Path) -> Frame:
    """One COCO photo with its instances drawn largest first (a smaller one in front keeps its pixels)."""
    rgb = real_photos.read_rgb(image)
    h, w = rgb.shape[:2]
    polygons = real_photos.coco_polygons(root, image, (w, h))
    instance = np.zeros((h, w), np.int32)
    areas = [cv2.contourArea(p) for p in polygons]
    for k in np.argsort(areas)[::-1]:
        cv2.fillPoly(instance, [polygons[k]], int(k) + 1)
    return Frame(rgb, instance)


def davis_frames(root: Path, split: str, every: int = 4) -> list[Frame]:
    """Every ``every``-th frame of the training (or held-out) videos, the object instance 1."""
    out = []
    for video in real_photos.davis_videos(root, split):
        frames, masks = real_photos.davis_video(root, video)
        for f, m in list(zip(frames, masks))[::every]:
            out.append(Frame(real_photos.read_rgb(f), real_photos.read_mask(m).astype(np.int32)))
    return out


def real_frames(root: Path, split: str, davis_every: int = 4) -> list[Frame]:
    """COCO and DAVIS frames of ``split`` from a ``real_train`` folder (``root/coco128_seg``, ``root/davis2016``)."""
    real_photos.check_split(split)
    coco = root / "coco128_seg"
    return ([coco_frame(coco, p) for p in real_photos.coco_images(coco, split)] +
            davis_frames(root / "davis2016", split, davis_every))
