"""Tiny data folders in the real layouts the project reads (COCO YOLO-seg, DAVIS, a 7-Scenes sweep), made by
the tests: the code that reads the real data runs on them unchanged."""

from pathlib import Path

import cv2
import numpy as np

from annotator.io import real_photos


def texture(rng: np.random.Generator, h: int, w: int, scale: int = 4) -> np.ndarray:
    small = rng.integers(0, 256, (h // scale + 1, w // scale + 1, 3)).astype(np.uint8)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_NEAREST)[:h, :w]


def make_real_train(root: Path, images: int = 30, frames: int = 6, size: tuple[int, int] = (96, 72)) -> Path:
    """A tiny ``real_train`` folder in the real layouts: COCO YOLO-seg photos with one square polygon and one
    smaller one inside it, DAVIS videos of a square moving over texture (two of them the held-out names)."""
    rng = np.random.default_rng(0)
    w, h = size
    (root / "coco128_seg" / "images" / "train2017").mkdir(parents=True)
    (root / "coco128_seg" / "labels" / "train2017").mkdir(parents=True)
    for i in range(images):
        img = texture(rng, h, w)
        cv2.rectangle(img, (20, 10), (60, 50), (200, 40, 40), -1)
        cv2.imwrite(str(root / "coco128_seg" / "images" / "train2017" / f"{i:012d}.jpg"), img)
        big = [20 / w, 10 / h, 61 / w, 10 / h, 61 / w, 51 / h, 20 / w, 51 / h]
        small = [30 / w, 20 / h, 40 / w, 20 / h, 40 / w, 30 / h, 30 / w, 30 / h]
        (root / "coco128_seg" / "labels" / "train2017" / f"{i:012d}.txt").write_text(
            "\n".join(" ".join(map(str, [c, *p])) for c, p in ((41, small), (56, big))))
    for video in ("alpha", *real_photos.DAVIS_HELD_OUT):
        for f in range(frames):
            img, mask = texture(rng, h, w), np.zeros((h, w), np.uint8)
            x = 10 + 5 * f
            cv2.rectangle(img, (x, 20), (x + 30, 50), (40, 200, 40), -1)
            cv2.rectangle(mask, (x, 20), (x + 30, 50), 255, -1)
            for sub, im in (("JPEGImages", img), ("Annotations", mask)):
                (root / "davis2016" / sub / video).mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(root / "davis2016" / sub / video / f"{f:05d}.{'jpg' if sub[0] == 'J' else 'png'}"), im)
    return root


def make_sweep(root: Path, frames: int = 40, size: tuple[int, int] = (160, 120), focal: float = 140.0) -> Path:
    """A 7-Scenes sweep of a textured floor (world z = 0, z up) seen from 1.2 m by a camera tilted down 50°,
    going 1 m along x and back (frame k and frame N-1-k see the same place, apart in time); exact depth."""
    root.mkdir(parents=True)
    w, h = size
    (root / "camera-intrinsics.txt").write_text(f"{focal} 0 {(w - 1) / 2}\n0 {focal} {(h - 1) / 2}\n0 0 1\n")
    tilt = np.radians(50)
    # camera axes in world: x right = world x, z forward = down-tilted along world y, y down = z x x
    forward = np.array([0.0, np.cos(tilt), -np.sin(tilt)])
    right = np.array([1.0, 0.0, 0.0])
    down = np.cross(forward, right)
    R_wc = np.stack([right, down, forward], 1)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(xs - (w - 1) / 2) / focal, (ys - (h - 1) / 2) / focal, np.ones_like(xs)], -1) @ R_wc.T
    for k in range(frames):
        phase = k / (frames - 1)
        centre = np.array([-0.5 + 2 * min(phase, 1 - phase), 0.0, 1.2])
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = R_wc, centre
        np.savetxt(root / f"frame-{k:06d}.pose.txt", pose)
        t = -centre[2] / rays[..., 2]  # the floor z = 0
        points = centre + t[..., None] * rays
        depth = t * (rays @ forward)
        checker = ((np.floor(points[..., 0] / 0.1) + np.floor(points[..., 1] / 0.1)) % 2).astype(np.float64)
        grey = (90 + 60 * checker).clip(0, 255).astype(np.uint8)
        cv2.imwrite(str(root / f"frame-{k:06d}.color.png"), np.dstack([grey, grey, grey]))
        cv2.imwrite(str(root / f"frame-{k:06d}.depth.png"), np.round(depth * 1000).astype(np.uint16))
    return root
