"""Real photographs with object masks, as the project's training data holds them: COCO instance
polygons (YOLO-seg) and DAVIS video masks, with the fixed held-out part of each source.

Layouts read (``../shared/data/real_train/``, its README): ``coco128_seg/images/train2017/*.jpg`` with
``labels/train2017/*.txt`` (YOLO-seg: ``class x1 y1 x2 y2 ...`` normalised polygon vertices, one
instance a line), and ``davis2016/JPEGImages/<video>/NNNNN.jpg`` with ``Annotations/<video>/NNNNN.png``
(255 = the object). Held out, never trained on: the last ``COCO_HELD_OUT`` COCO images (sorted by
name) and the DAVIS videos ``DAVIS_HELD_OUT``; the segmenter's and the backdrop generator's splits.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from annotator.errors import InputError

COCO_HELD_OUT = 28  # the last images of the sorted list
DAVIS_HELD_OUT = ("paragliding-launch", "scooter-black")  # the last two videos by name
SPLITS = ("train", "held-out")


def read_rgb(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise InputError(f"{path}: missing or unreadable image")
    return np.ascontiguousarray(bgr[..., ::-1])


def check_split(split: str) -> None:
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}")


def coco_images(root: Path, split: str | None = None) -> list[Path]:
    """The images of a COCO YOLO-seg folder (``root/images/train2017``), sorted by name; of ``split`` if given."""
    images = sorted((Path(root) / "images" / "train2017").glob("*.jpg"))
    if not images:
        raise InputError(f"{root}: no images/train2017/*.jpg; give a COCO folder in the YOLO-seg layout "
                         "(e.g. ../shared/data/real_train/coco128_seg)")
    if split is None:
        return images
    check_split(split)
    return images[:-COCO_HELD_OUT] if split == "train" else images[-COCO_HELD_OUT:]


def coco_polygons(root: Path, image: Path, size: tuple[int, int]) -> list[np.ndarray]:
    """The instance polygons of one COCO image of ``size`` (W, H), in pixels, in the label file's order."""
    label = Path(root) / "labels" / "train2017" / f"{image.stem}.txt"
    polygons = []
    for line in (label.read_text().splitlines() if label.is_file() else []):
        values = line.split()
        if len(values) >= 7:
            xy = np.array(values[1:], np.float64).reshape(-1, 2) * size
            polygons.append(np.round(xy).astype(np.int32))
    return polygons


def davis_videos(root: Path, split: str | None = None) -> list[str]:
    """The videos of a DAVIS folder, sorted by name; of ``split`` if given."""
    root = Path(root)
    videos = sorted(p.name for p in (root / "JPEGImages").iterdir() if p.is_dir()) if (root / "JPEGImages").is_dir() \
        else []
    if not videos:
        raise InputError(f"{root}: no JPEGImages/<video>/ folders; give a DAVIS folder "
                         "(e.g. ../shared/data/real_train/davis2016)")
    if split is None:
        return videos
    check_split(split)
    return [v for v in videos if (v in DAVIS_HELD_OUT) == (split == "held-out")]


def davis_video(root: Path, video: str) -> tuple[list[Path], list[Path]]:
    """A DAVIS video's frames and their masks, in order."""
    frames = sorted((Path(root) / "JPEGImages" / video).glob("*.jpg"))
    masks = [Path(root) / "Annotations" / video / f"{f.stem}.png" for f in frames]
    missing = [m for m in masks if not m.is_file()]
    if not frames or missing:
        raise InputError(f"{Path(root) / 'JPEGImages' / video}: " + ("no frames" if not frames else
                         f"{len(missing)} frame(s) without a mask, e.g. {missing[0]}"))
    return frames, masks


def read_mask(path: Path) -> np.ndarray:
    mask = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if mask is None:
        raise InputError(f"{path}: missing or unreadable mask")
    return mask > 127
