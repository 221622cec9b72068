"""Stage: decode a recording into working frames, cached on disk (``annotate ingest``).

Sampling is by stride, by time, or a fixed keyframe count with the paper's rule
``linspace(0, L-1, T).round()`` (indices repeat when the video is shorter than T). Frames are
resized to a working resolution that keeps the aspect ratio and stored losslessly under
``<out>/frames/<name>/``; a rerun with the same source and settings decodes nothing.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from annotator.boxes import Box, scaled
from annotator.errors import InputError
from annotator.io.atomic import write_image, write_json
from annotator.io.cache import Damaged, cached_dir
from annotator.io.recording import open_recording
from annotator.threads import thread_map

INGEST_VERSION = 1
PNG_END = b"IEND\xaeB`\x82"  # the last 8 bytes of every PNG: its IEND chunk's type and CRC
# zlib's fastest level with one row filter ("up") instead of libpng's per-row choice: writing 2x and reading 1.6x
# faster at 640x480, 4 % larger on real photos (smaller on generated frames); lossless either way
PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP]

confs = {"default": {"stride": 1, "max_side": 640}}


def keyframe_indices(num_frames: int, count: int) -> list[int]:
    """The paper's keyframe rule: ``linspace(0, L-1, T).round()``."""
    return np.linspace(0, num_frames - 1, count).round().astype(int).tolist()


def keyframes_within(num_frames: int, count: int) -> list[int]:
    """The paper's rule, never asking for more frames than the recording has: with T > L every
    frame once (the rule itself would repeat frames, at the cost of T decoded images)."""
    return keyframe_indices(num_frames, min(count, num_frames))


def cache_name(text: str) -> str:
    """A recording's name made safe as one folder name inside the output folder."""
    name = re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("._")
    return name or "recording"


def sample_indices(num_frames: int, fps: float | None, *, stride: int | None = None,
                   every_s: float | None = None, keyframes: int | None = None, source: str = "") -> list[int]:
    """Frame indices to keep: exactly one of ``stride``, ``every_s`` (seconds) or ``keyframes``."""
    given = [k for k, v in (("stride", stride), ("every_s", every_s), ("keyframes", keyframes)) if v is not None]
    if len(given) > 1:
        raise InputError(f"choose one sampling rule, not {' and '.join(given)}")
    if keyframes is not None:
        if keyframes < 1:
            raise InputError(f"keyframes must be >= 1 (got {keyframes})")
        return keyframes_within(num_frames, keyframes)
    if every_s is not None:
        if not fps:
            raise InputError(f"{source}: has no frame rate (a folder of images); sample by stride or "
                             "keyframes, or give its fps")
        if every_s <= 0:
            raise InputError(f"the sampling interval must be > 0 s (got {every_s})")
        times = np.arange(0, num_frames / fps, every_s)
        return sorted(set(np.minimum(np.round(times * fps).astype(int), num_frames - 1).tolist()))
    stride = 1 if stride is None else stride
    if stride < 1:
        raise InputError(f"stride must be >= 1 (got {stride})")
    return list(range(0, num_frames, stride))


def working_size(size: tuple[int, int], max_side: int | None) -> tuple[int, int]:
    """(width, height) scaled so the longer side is at most ``max_side``, aspect kept."""
    w, h = size
    if not max_side or max(w, h) <= max_side:
        return w, h
    s = max_side / max(w, h)
    return max(1, round(w * s)), max(1, round(h * s))


@dataclass
class FrameSet:
    """The working frames of one recording, as cached on disk."""

    name: str
    root: Path
    source: str
    source_indices: list[int]  # working frame i is source frame source_indices[i]
    size: tuple[int, int]  # working (width, height)
    source_size: tuple[int, int]
    fps: float | None
    source_frames: int

    def __len__(self) -> int:
        return len(self.source_indices)

    @property
    def scale(self) -> tuple[float, float]:
        """(sx, sy): working pixels per source pixel."""
        return self.size[0] / self.source_size[0], self.size[1] / self.source_size[1]

    def to_working(self, box) -> Box:
        """A box (or a point's (x, y, x, y)) from source to working pixels."""
        return scaled(box, *self.scale)

    def to_source(self, box) -> Box:
        """A box (or a point's (x, y, x, y)) from working to source pixels."""
        return scaled(box, self.source_size[0] / self.size[0], self.source_size[1] / self.size[1])

    def working_frame(self, source_frame: int) -> int:
        """The working frame nearest to a source frame number."""
        return int(np.abs(np.asarray(self.source_indices) - source_frame).argmin())

    def working_frame_of(self, source_frame: int) -> int | None:
        """The working frame that is source ``source_frame`` itself (None where the working frames skip it)."""
        w = self.working_frame(source_frame)
        return w if self.source_indices[w] == source_frame else None

    def path(self, i: int) -> Path:
        return self.root / f"{i:06d}.png"

    def image(self, i: int) -> np.ndarray:
        """Working frame i as RGB uint8."""
        bgr = cv2.imread(str(self.path(i)), cv2.IMREAD_COLOR)
        if bgr is None:
            raise InputError(f"{self.path(i)}: cached frame is missing; delete {self.root} and rerun")
        return bgr[..., ::-1]

    def intact(self) -> bool:
        """Whether every cached frame is a whole PNG (ends with its IEND chunk): a frame emptied or cut short since
        it was written (a full disk, a copy broken off) makes the cache be decoded again."""
        for i in range(len(self)):
            try:
                with open(self.path(i), "rb") as f:
                    f.seek(-len(PNG_END), os.SEEK_END)
                    if f.read() != PNG_END:
                        return False
            except OSError:
                return False
        return True

    @classmethod
    def load(cls, root: Path) -> "FrameSet":
        d = json.loads((root / "index.json").read_text())
        return cls(d["name"], root, d["source"], d["source_indices"], tuple(d["size"]),
                   tuple(d["source_size"]), d["fps"], d["source_frames"])


def _cache_key(path: Path, conf: dict, fps: float | None) -> dict:
    st = path.stat() if path.is_file() else None
    files = sorted(p.name for p in path.iterdir()) if path.is_dir() else None
    return {"version": INGEST_VERSION, "source": str(path.resolve()), "conf": conf, "fps": fps,
            "bytes": st.st_size if st else None, "mtime_ns": st.st_mtime_ns if st else None,
            "files": files}


def main(conf: dict, recording: str | Path, out_dir: str | Path, name: str | None = None,
         fps: float | None = None, progress: bool = True, force: bool = False) -> FrameSet:
    """Decode ``recording`` into ``out_dir/frames/<name>/`` (reused when already there). ``name``
    (default: the recording's) is made one safe folder name, so nothing lands outside ``out_dir``."""
    recording, out_dir = Path(recording), Path(out_dir)
    rec = open_recording(recording, fps)
    name = cache_name(name or recording.resolve().stem)
    root = out_dir / "frames" / name
    key = _cache_key(recording, conf, fps)

    def load(root: Path) -> FrameSet:
        cached = FrameSet.load(root)
        if not cached.intact():
            raise Damaged("a cached frame is damaged")
        return cached

    def build(tmp: Path) -> None:
        indices = sample_indices(rec.num_frames, rec.fps, stride=conf.get("stride"), every_s=conf.get("every_s"),
                                 keyframes=conf.get("keyframes"), source=str(recording))
        size = working_size(rec.size, conf.get("max_side"))
        bar = tqdm(total=len(indices), desc=f"decode {name}", unit="frame", disable=not progress, leave=False)

        def store(numbered: tuple[int, tuple[int, np.ndarray]]) -> int:
            i, (idx, frame) = numbered
            if size != rec.size:
                frame = cv2.resize(frame, size, interpolation=cv2.INTER_AREA)
            write_image(tmp / f"{i:06d}.png", frame, PNG_PARAMS)
            return idx

        written = []
        for idx in thread_map(store, enumerate(rec.frames(indices))):  # decoding here, resizing and PNG in threads
            written.append(idx)
            bar.update()
        bar.close()
        write_json(tmp / "index.json", {
            "key": key, "name": name, "source": str(recording), "source_indices": written,
            "size": list(size), "source_size": list(rec.size), "fps": rec.fps, "source_frames": rec.num_frames})

    return cached_dir(root, key, load, build, "ingest", "frame", "decoding again", force=force)
