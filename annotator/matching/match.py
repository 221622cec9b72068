"""Local feature matching (mutual nearest neighbours + ratio test) and geometric verification
(fundamental matrix, MAGSAC++): the inlier count says whether two frames see the same thing."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

confs = {"mnn-ratio": {"ratio": 0.85, "ransac_px": 1.0, "min_matches": 12}}


def match_descriptors(conf: dict, d0: np.ndarray, d1: np.ndarray) -> np.ndarray:
    """(M, 2) index pairs: mutual nearest neighbours that pass Lowe's ratio test."""
    if len(d0) < 2 or len(d1) < 2:
        return np.zeros((0, 2), np.int64)
    sim = d0 @ d1.T
    rows = np.arange(len(d0))
    nn01 = sim.argmax(1)
    # along rows of the transpose: 10x faster than argmax(0); OpenCV's blocked transpose, as NumPy's strided copy
    # thrashes the cache on the power-of-two widths of capped feature counts (2048²: 9 ms against 64 ms)
    nn10 = cv2.transpose(sim).argmax(1)
    mutual = nn10[nn01] == rows
    best = sim[rows, nn01]
    sim[rows, nn01] = -np.inf  # the second best is the row's largest but the best (a tie stays a tie)
    top2 = np.stack([best, sim.max(1)], 1)
    dist = np.sqrt(np.maximum(2 - 2 * top2, 0))  # unit descriptors: distance from dot product
    ratio_ok = dist[:, 0] < conf["ratio"] * np.maximum(dist[:, 1], 1e-9)
    keep = np.flatnonzero(mutual & ratio_ok)
    return np.stack([keep, nn01[keep]], 1)


@dataclass
class VerifiedMatches:
    matches: np.ndarray  # (M, 2) keypoint indices (frame 0, frame 1)
    inliers: np.ndarray  # (M,) bool, epipolar inliers

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())


def verify(conf: dict, kp0: np.ndarray, kp1: np.ndarray, matches: np.ndarray,
           image_size: tuple[int, int]) -> VerifiedMatches:
    """Fundamental-matrix inliers (threshold scaled to the image size, ``ransac_px`` at 640 px)."""
    if len(matches) < conf["min_matches"]:
        return VerifiedMatches(matches, np.zeros(len(matches), bool))
    thr = conf["ransac_px"] * max(image_size) / 640
    try:
        _, mask = cv2.findFundamentalMat(kp0[matches[:, 0]], kp1[matches[:, 1]], cv2.USAC_MAGSAC, thr, 0.999, 2000)
    except cv2.error:  # USAC asserts on some degenerate configurations: no model, no inliers
        mask = None
    inl = np.zeros(len(matches), bool) if mask is None else mask.ravel().astype(bool)
    return VerifiedMatches(matches, inl)
