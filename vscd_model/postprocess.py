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


def region_scores(prob: np.ndarray, target: np.ndarray, threshold: float, min_area: float) -> list[tuple[float, bool]]:
    """(mean probability, true) of every 8-connected region of ``prob >= threshold`` of at least ``min_area`` × the
    frame: true where at least half of its pixels are changed in ``target`` (a coverage or binary map)."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats((prob >= threshold).astype(np.uint8), connectivity=8)
    changed = target >= 0.5
    return [(float(prob[pixels].mean()), bool(changed[pixels].mean() >= 0.5))
            for i in range(1, n) if stats[i, cv2.CC_STAT_AREA] >= min_area * prob.size
            for pixels in [labels == i]]


SIGHTING_SCORES = tuple(round(0.5 + 0.02 * i, 2) for i in range(25))  # 0.50 … 0.98
# what the default model's regions of mean probability ≥ 0.9 (its bar before calibration) reach on its validation
# pairs (0.861): each model's bar is where its own regions reach the same
SIGHTING_PRECISION = 0.86


def sighting_score(scored: list[tuple[float, bool]], precision: float = SIGHTING_PRECISION) -> float:
    """The lowest mean probability (of ``SIGHTING_SCORES``) from which on at least ``precision`` of a model's
    regions are true changes: the proposals' bar for an object seen once, calibrated per model, as models mark
    with their own confidence (on their validation pairs the default model's regions reach 86 % from 0.90 on,
    bundled-real's from 0.88 on). The highest grid value where none reaches it."""
    for s in SIGHTING_SCORES:
        above = [true for score, true in scored if score >= s]
        if above and np.mean(above) >= precision:
            return s
    return SIGHTING_SCORES[-1]


def best_setting(score: Callable[[float, float], float], thresholds, min_areas):
    """The (threshold, minimum region size) with the highest ``score`` on the grid (the first on
    a tie), its score, and the whole grid: how the model and the baseline are calibrated."""
    grid = {(t, a): score(t, a) for t in thresholds for a in min_areas}
    setting, best = max(grid.items(), key=lambda kv: kv[1])
    return setting, best, grid
