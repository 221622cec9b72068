"""Recordings: a video file (anything OpenCV decodes) or a folder of images, behind one
interface. Frames are streamed in order; a whole video is never held in memory."""

from __future__ import annotations

import hashlib
import os
import re
from abc import ABC, abstractmethod
from collections.abc import Iterable, Iterator
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from annotator.errors import InputError

VIDEO_EXTENSIONS = {".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm", ".mpg", ".mpeg", ".wmv"}
IMAGE_EXTENSIONS = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"}


def natural_key(name: str) -> list:
    """Sort key that orders frame_2 before frame_10."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


class Recording(ABC):
    """A sequence of RGB frames of one size."""

    path: Path
    num_frames: int
    fps: float | None
    size: tuple[int, int]  # (width, height)

    @abstractmethod
    def frames(self, indices: Iterable[int] | None = None) -> Iterator[tuple[int, np.ndarray]]:
        """Yield (index, RGB uint8 frame) for ``indices`` (ascending; repeats allowed), all when None."""

    def __repr__(self) -> str:
        fps = f"{self.fps:g} fps" if self.fps else "no fps"
        return f"{type(self).__name__}({self.path}, {self.num_frames} frames, {self.size[0]}x{self.size[1]}, {fps})"


class VideoRecording(Recording):
    def __init__(self, path: Path):
        self.path = path
        cap = self._open()
        ok, first = cap.read()
        if not ok or first is None:
            raise InputError(f"{path}: no frame could be decoded (empty or corrupt video); re-export it "
                             "or pass a folder of images")
        self.size = (first.shape[1], first.shape[0])
        fps = cap.get(cv2.CAP_PROP_FPS)
        self.fps = float(fps) if fps and np.isfinite(fps) and fps > 0 else None
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        if count <= 0:  # some containers do not store it: count by demuxing (no decode)
            count = 1
            while cap.grab():
                count += 1
        cap.release()
        self.num_frames = count

    def _open(self) -> cv2.VideoCapture:
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            raise InputError(f"{self.path}: OpenCV cannot open this video (corrupt or unsupported codec); "
                             "convert it to mp4 or pass a folder of images")
        return cap

    def frames(self, indices=None):
        wanted = range(self.num_frames) if indices is None else sorted(indices)
        cap = self._open()
        pos = 0  # index of the next frame the capture will return
        frame = None
        try:
            for idx in wanted:
                if not 0 <= idx < self.num_frames:
                    raise IndexError(f"frame {idx} outside 0..{self.num_frames - 1}")
                if frame is not None and idx == pos - 1:  # a repeated index
                    yield idx, frame
                    continue
                while pos < idx:
                    if not cap.grab():
                        self._truncated(pos)
                    pos += 1
                ok, bgr = cap.read()
                if not ok or bgr is None:
                    self._truncated(pos)
                pos += 1
                if (bgr.shape[1], bgr.shape[0]) != self.size:
                    raise InputError(f"{self.path}: frame {idx} is {bgr.shape[1]}x{bgr.shape[0]}, the video "
                                     f"started at {self.size[0]}x{self.size[1]}; re-encode it at one size")
                frame = np.ascontiguousarray(bgr[..., ::-1])
                yield idx, frame
        finally:
            cap.release()

    def _truncated(self, pos: int):
        raise InputError(f"{self.path}: frame {pos} of {self.num_frames} could not be decoded (truncated or "
                         "corrupt video); re-export it")


class ImageFolderRecording(Recording):
    def __init__(self, path: Path, fps: float | None = None):
        self.path = path
        files = [p for p in path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS]
        if not files:
            raise InputError(f"{path}: folder holds no images ({', '.join(sorted(IMAGE_EXTENSIONS))}); "
                             "pass a folder of frames or a video file")
        self.files = sorted(files, key=lambda p: natural_key(p.name))
        sizes = {}
        for f in self.files:
            try:
                with Image.open(f) as im:
                    sizes.setdefault(im.size, f)
            except (OSError, ValueError):
                raise InputError(f"{f}: not a readable image; remove or replace it") from None
        if len(sizes) > 1:
            (s1, f1), (s2, f2) = list(sizes.items())[:2]
            raise InputError(f"{path}: frames have mixed sizes ({f1.name} is {s1[0]}x{s1[1]}, {f2.name} is "
                             f"{s2[0]}x{s2[1]}); resize them to one size")
        self.size = next(iter(sizes))
        self.num_frames = len(self.files)
        self.fps = fps

    def frames(self, indices=None):
        wanted = range(self.num_frames) if indices is None else sorted(indices)
        for idx in wanted:
            bgr = cv2.imread(str(self.files[idx]), cv2.IMREAD_COLOR)
            if bgr is None:
                raise InputError(f"{self.files[idx]}: image could not be decoded (corrupt file); replace it")
            yield idx, np.ascontiguousarray(bgr[..., ::-1])


def open_recording(path: str | Path, fps: float | None = None) -> Recording:
    """Open a video file or an image folder; ``fps`` gives a folder its frame rate."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file or folder")
    if not os.access(path, os.R_OK | (os.X_OK if path.is_dir() else 0)):
        raise InputError(f"{path}: permission denied (not readable); make it readable for you, e.g. chmod u+r")
    if path.is_dir():
        return ImageFolderRecording(path, fps)
    if path.suffix.lower() in IMAGE_EXTENSIONS:
        raise InputError(f"{path}: a single image is not a recording; pass its folder or a video")
    return VideoRecording(path)


def fingerprint(path: str | Path) -> str:
    """Identifies a recording's content cheaply (size and the first and last MiB of a video; the
    names and sizes of a folder's images), wherever it was moved or copied to."""
    path = Path(path)
    h = hashlib.sha1()
    if path.is_dir():
        for p in sorted(path.iterdir()):
            if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS:
                h.update(f"{p.name}:{p.stat().st_size};".encode())
    else:
        size = path.stat().st_size
        h.update(str(size).encode())
        with open(path, "rb") as f:
            h.update(f.read(1 << 20))
            f.seek(max(0, size - (1 << 20)))
            h.update(f.read(1 << 20))
    return h.hexdigest()
