"""Write files and folders under a temporary name, then rename: a crash never leaves a
half-written result behind, and what was there before survives until the new one is complete."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np


@contextlib.contextmanager
def atomic_dir(final: Path):
    """Yield a temporary sibling folder; on success it replaces ``final``."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".tmp", dir=final.parent))
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if final.exists():
        old = final.with_name(f".{final.name}.old")
        shutil.rmtree(old, ignore_errors=True)
        final.rename(old)
        tmp.rename(final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        tmp.rename(final)


def _tmp_sibling(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    return path.with_name(f".{path.name}.{os.getpid()}.tmp{path.suffix}")


def write_json(path: Path, obj) -> None:
    path = Path(path)
    tmp = _tmp_sibling(path)
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def write_image(path: Path, image: np.ndarray, params: list[int] | None = None) -> None:
    """Write an image with OpenCV (RGB input for 3-channel images)."""
    path = Path(path)
    tmp = _tmp_sibling(path)
    img = image[..., ::-1] if image.ndim == 3 else image
    if not cv2.imwrite(str(tmp), np.ascontiguousarray(img), params or []):
        raise OSError(f"could not write {path}")
    os.replace(tmp, path)
