"""Boxes, one convention everywhere: (x0, y0, x1, y1) in pixels, x1 and y1 one past the last pixel (a mask's box
holds every pixel of it; a 1-pixel mask at (x, y) has the box (x, y, x + 1, y + 1))."""

from __future__ import annotations

import numpy as np

Box = tuple[float, float, float, float]


def box_of(mask: np.ndarray) -> Box | None:
    """The box of a mask's pixels (None for an empty mask). From the rows and columns that hold any pixel: a
    30th of the time of listing every pixel on a 640x480 mask."""
    rows, cols = np.flatnonzero(np.any(mask, 1)), np.flatnonzero(np.any(mask, 0))
    if len(cols) == 0:
        return None
    return float(cols[0]), float(rows[0]), float(cols[-1] + 1), float(rows[-1] + 1)


def box_iou(a, b) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def clipped(box, size: tuple[int, int]) -> Box:
    """``box`` cut to a frame of ``size`` (w, h)."""
    return max(box[0], 0.0), max(box[1], 0.0), min(box[2], float(size[0])), min(box[3], float(size[1]))


def scaled(box, sx: float, sy: float) -> Box:
    return box[0] * sx, box[1] * sy, box[2] * sx, box[3] * sy


def corners(mask: np.ndarray) -> np.ndarray:
    """A (non-empty) mask's extreme pixels (x0, y0, x1, y1: x1 and y1 *on* the last pixel), float32: the box
    prompt the segmenter's training and its evaluation draw, as SAM's training does."""
    x0, y0, x1, y1 = box_of(mask)
    return np.array([x0, y0, x1 - 1, y1 - 1], np.float32)
