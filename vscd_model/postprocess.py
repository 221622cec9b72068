"""Probability maps → binary change masks: threshold, then drop connected regions smaller than a
share of the frame (isolated false alarms cost a whole frame's F1 on frames without change)."""

from __future__ import annotations

import cv2
import numpy as np


def remove_small_regions(mask: np.ndarray, min_area: float) -> np.ndarray:
    """Keep 8-connected regions of at least ``min_area`` × the frame's pixels."""
    if min_area <= 0 or not mask.any():
        return mask.astype(bool)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    keep = np.zeros(n, bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_area * mask.size
    return keep[lab]


def binarize(prob: np.ndarray, threshold: float = 0.5, min_area: float = 0.0) -> np.ndarray:
    return remove_small_regions(prob >= threshold, min_area)
