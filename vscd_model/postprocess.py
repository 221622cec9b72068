"""Probability maps → binary change masks: threshold, then drop connected regions smaller than a
share of the frame (isolated false alarms cost a whole frame's F1 on frames without change)."""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np

from annotator.score import paper_f1

THRESHOLDS = (0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)  # the model's probability thresholds
MIN_AREAS = (0.0, 0.001, 0.002, 0.004, 0.008, 0.012, 0.016, 0.024)  # shares of the frame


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


def frame_f1(pred: np.ndarray, target: np.ndarray) -> float:
    """The paper's frame-wise F1 of one binary prediction against a (coverage or binary) target."""
    p, t = pred.astype(bool), target >= 0.5
    return float(paper_f1(int((p & t).sum()), int((p & ~t).sum()), int((~p & t).sum())))


def best_setting(score: Callable[[float, float], float], thresholds, min_areas):
    """The (threshold, minimum region size) with the highest ``score`` on the grid (the first on
    a tie), its score, and the whole grid: how the model and the baseline are calibrated."""
    grid = {(t, a): score(t, a) for t in thresholds for a in min_areas}
    setting, best = max(grid.items(), key=lambda kv: kv[1])
    return setting, best, grid
