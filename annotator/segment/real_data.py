"""Real photographs with masks for the bundled segmenter: COCO instance polygons and DAVIS video masks.

Both become ``data.Frame`` records (an RGB image and an instance map), so the crop sampler and the
prompts are the generated frames' own. A fixed part of each source is held out, never trained on:
the last ``COCO_HELD_OUT`` COCO images (sorted by name) and the DAVIS videos ``DAVIS_HELD_OUT``; the
training checkpoint is chosen on them and the model card reports them.

Layouts read (``../shared/data/real_train/``, its README): ``coco128_seg/images/train2017/*.jpg`` with
``labels/train2017/*.txt`` (YOLO-seg: ``class x1 y1 x2 y2 ...`` normalised polygon vertices, one
instance a line), and ``davis2016/JPEGImages/<video>/NNNNN.jpg`` with ``Annotations/<video>/NNNNN.png``
(255 = the object).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from annotator.errors import InputError
from annotator.segment.data import Frame

COCO_HELD_OUT = 28  # the last images of the sorted list
DAVIS_HELD_OUT = ("paragliding-launch", "scooter-black")  # the last two videos by name
SPLITS = ("train", "held-out")


def _read_rgb(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise InputError(f"{path}: missing or unreadable image")
    return np.ascontiguousarray(bgr[..., ::-1])


def coco_images(root: Path) -> list[Path]:
    """The images of a COCO YOLO-seg folder (``root/images/train2017``), sorted by name."""
    images = sorted((root / "images" / "train2017").glob("*.jpg"))
    if not images:
        raise InputError(f"{root}: no images/train2017/*.jpg; give a COCO folder in the YOLO-seg layout "
                         "(e.g. ../shared/data/real_train/coco128_seg)")
    return images


def coco_frame(root: Path, image: Path) -> Frame:
    """One COCO photo with its instances drawn largest first (a smaller one in front keeps its pixels)."""
    rgb = _read_rgb(image)
    h, w = rgb.shape[:2]
    label = root / "labels" / "train2017" / f"{image.stem}.txt"
    polygons = []
    for line in (label.read_text().splitlines() if label.is_file() else []):
        values = line.split()
        if len(values) >= 7:
            xy = np.array(values[1:], np.float64).reshape(-1, 2) * (w, h)
            polygons.append(np.round(xy).astype(np.int32))
    instance = np.zeros((h, w), np.int32)
    areas = [cv2.contourArea(p) for p in polygons]
    for k in np.argsort(areas)[::-1]:
        cv2.fillPoly(instance, [polygons[k]], int(k) + 1)
    return Frame(rgb, instance)


def coco_frames(root: Path, split: str) -> list[Frame]:
    images = coco_images(root)
    chosen = images[:-COCO_HELD_OUT] if split == "train" else images[-COCO_HELD_OUT:]
    return [coco_frame(root, p) for p in chosen]


def davis_videos(root: Path) -> list[str]:
    videos = sorted(p.name for p in (root / "JPEGImages").iterdir() if p.is_dir()) if (root / "JPEGImages").is_dir() \
        else []
    if not videos:
        raise InputError(f"{root}: no JPEGImages/<video>/ folders; give a DAVIS folder "
                         "(e.g. ../shared/data/real_train/davis2016)")
    return videos


def davis_video(root: Path, video: str) -> tuple[list[Path], list[Path]]:
    """A DAVIS video's frames and their masks, in order."""
    frames = sorted((root / "JPEGImages" / video).glob("*.jpg"))
    masks = [root / "Annotations" / video / f"{f.stem}.png" for f in frames]
    missing = [m for m in masks if not m.is_file()]
    if not frames or missing:
        raise InputError(f"{root / 'JPEGImages' / video}: " + ("no frames" if not frames else
                         f"{len(missing)} frame(s) without a mask, e.g. {missing[0]}"))
    return frames, masks


def read_mask(path: Path) -> np.ndarray:
    mask = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if mask is None:
        raise InputError(f"{path}: missing or unreadable mask")
    return mask > 127


def davis_frames(root: Path, split: str, every: int = 4) -> list[Frame]:
    """Every ``every``-th frame of the training (or held-out) videos, the object instance 1."""
    out = []
    for video in davis_videos(root):
        if (video in DAVIS_HELD_OUT) != (split == "held-out"):
            continue
        frames, masks = davis_video(root, video)
        for f, m in list(zip(frames, masks))[::every]:
            out.append(Frame(_read_rgb(f), read_mask(m).astype(np.int32)))
    return out


def real_frames(root: Path, split: str, davis_every: int = 4) -> list[Frame]:
    """COCO and DAVIS frames of ``split`` from a ``real_train`` folder (``root/coco128_seg``, ``root/davis2016``)."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}")
    return coco_frames(root / "coco128_seg", split) + davis_frames(root / "davis2016", split, davis_every)
