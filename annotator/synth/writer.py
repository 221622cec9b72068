"""Writing a generated pair's recordings and per-frame maps (procedural rooms and real backdrops alike)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from annotator.io.atomic import write_image


class RecordingWriter:
    """One recording of a pair, frame by frame: an mp4 video or a folder of PNG frames."""

    def __init__(self, root: Path, name: str, fmt: str, fps: float, size: tuple[int, int]):
        self.fmt = fmt
        if fmt == "video":
            self.path = root / f"{name}.mp4"
            self.video = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), fps, tuple(size))
            if not self.video.isOpened():
                raise RuntimeError("OpenCV cannot write mp4 video here; use format=frames")
        else:
            self.path = root / name
            self.path.mkdir()
        self.n = 0

    def write(self, rgb: np.ndarray) -> None:
        if self.fmt == "video":
            self.video.write(np.ascontiguousarray(rgb[..., ::-1]))
        else:
            write_image(self.path / f"{self.n:06d}.png", rgb)
        self.n += 1

    def close(self) -> None:
        if self.fmt == "video":
            self.video.release()


def save_maps(gt: Path, rec: str, i: int, depth: np.ndarray, instance: np.ndarray) -> None:
    """Frame i's depth (metres -> uint16 mm, 0 = none) and instance ids under ``gt/depth|instance/<rec>/``."""
    mm = np.where(np.isfinite(depth), np.round(depth * 1000), 0).clip(0, 65535).astype(np.uint16)
    png = [cv2.IMWRITE_PNG_COMPRESSION, 6]  # ~3x smaller than OpenCV's default level, ~5 ms a map
    write_image(gt / "depth" / rec / f"{i:06d}.png", mm, png)
    write_image(gt / "instance" / rec / f"{i:06d}.png", instance.astype(np.uint16), png)
