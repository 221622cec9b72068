"""Homography warps (MAGSAC++): global, or local to one object (matches near its mask).

Pixel convention: OpenCV (centre of the top-left pixel at (0, 0)) for points, images and masks.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

confs = {
    "global": {"ransac_px": 3.0, "min_inliers": 15, "min_spread": 0.04, "margin": None},
    "local": {"ransac_px": 3.0, "min_inliers": 12, "min_spread": 0.02, "margin": 2.0, "margin_up": 0.25},
}


@dataclass
class Warp:
    """A map from source-frame pixels to query-frame pixels."""

    mode: str  # homography-global | homography-local | colmap-plane | colmap-hull
    H: np.ndarray | None  # 3x3 for homographies (source → query)
    inliers: int
    reliable: bool
    reason: str  # why it is (un)reliable

    def warp_points(self, pts: np.ndarray) -> np.ndarray:
        return warp_points(self.H, pts)

    def warp_mask(self, mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        return warp_mask(self.H, mask, size)

    def warp_image(self, image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        return warp_image(self.H, image, size)


def warp_points(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    p = np.asarray(pts, np.float64).reshape(-1, 2)
    q = np.c_[p, np.ones(len(p))] @ H.T
    return q[:, :2] / q[:, 2:3]


def warp_mask(H: np.ndarray, mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Warp a boolean mask into an image of ``size`` (W, H): bilinear, then > 0.5, so the
    boundary lands where the continuous warp puts it (nearest-neighbour loses ~0.5 px a side)."""
    out = cv2.warpPerspective(mask.astype(np.float32), H, tuple(size), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out > 0.5


def warp_image(H: np.ndarray, image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    return cv2.warpPerspective(image, H, tuple(size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def _degeneracy(H: np.ndarray, region: tuple[float, float, float, float], image_size: tuple[int, int]) -> str:
    """Why ``H`` is unusable on the source ``region`` (x0, y0, x1, y1), or "" when it is fine.
    Conditioning is judged in normalised coordinates (image scaled to unit size)."""
    if not np.all(np.isfinite(H)) or abs(H[2, 2]) < 1e-12:
        return "non-finite homography"
    s = 1.0 / max(image_size)
    N = np.diag([s, s, 1.0])
    Hn = N @ H @ np.linalg.inv(N)
    Hn = Hn / Hn[2, 2]
    det = np.linalg.det(Hn[:2, :2])
    if det <= 0:
        return "orientation-reversing homography"
    if not 0.1 < det < 10:
        return f"extreme scale change (det {det:.2g})"
    x0, y0, x1, y1 = region
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)
    denom = np.c_[corners, np.ones(4)] @ H[2]
    if np.any(denom * np.sign(H[2, 2]) <= 0):
        return "region crosses the horizon line"
    w = warp_points(H, corners)
    e = np.roll(w, -1, 0) - w  # edge vectors
    cross = e[:, 0] * np.roll(e, -1, 0)[:, 1] - e[:, 1] * np.roll(e, -1, 0)[:, 0]
    if not (all(c > 0 for c in cross) or all(c < 0 for c in cross)):
        return "warped region is not convex"
    return ""


def estimate(src: np.ndarray, dst: np.ndarray, conf: dict, image_size: tuple[int, int],
             region: tuple[float, float, float, float] | None = None, mode: str = "homography-global") -> Warp:
    """Homography from matched points (source → query) with checks on inliers, spread and shape."""
    if len(src) < max(conf["min_inliers"], 4):
        return Warp(mode, None, 0, False, f"too few matches ({len(src)} < {conf['min_inliers']})")
    thr = conf["ransac_px"] * max(image_size) / 640
    try:
        H, mask = cv2.findHomography(src.astype(np.float32), dst.astype(np.float32), cv2.USAC_MAGSAC, thr,
                                     maxIters=5000, confidence=0.999)
    except cv2.error:
        H, mask = None, None
    if H is None:
        return Warp(mode, None, 0, False, "estimation failed")
    inl = mask.ravel().astype(bool)
    n = int(inl.sum())
    W, Hh = image_size
    region = region or (0, 0, W - 1, Hh - 1)
    if n < conf["min_inliers"]:
        return Warp(mode, H, n, False, f"too few inliers ({n} < {conf['min_inliers']})")
    pts = src[inl].astype(np.float32)
    area = cv2.contourArea(cv2.convexHull(pts)) if n >= 3 else 0.0
    region_area = max((region[2] - region[0]) * (region[3] - region[1]), 1.0)
    if area < conf["min_spread"] * region_area:
        return Warp(mode, H, n, False, f"inliers badly spread (hull {area / region_area:.1%} of the region)")
    why = _degeneracy(H, region, image_size)
    return Warp(mode, H, n, not why, why or f"{n} inliers")


def global_warp(src_kp: np.ndarray, dst_kp: np.ndarray, matches: np.ndarray, image_size, conf=None) -> Warp:
    """Whole-frame homography from putative matches (src frame keypoints → query keypoints)."""
    conf = conf or confs["global"]
    return estimate(src_kp[matches[:, 0]], dst_kp[matches[:, 1]], conf, image_size)


def local_warp(src_kp: np.ndarray, dst_kp: np.ndarray, matches: np.ndarray, src_mask: np.ndarray, image_size,
               conf=None) -> Warp:
    """Homography from the matches whose source keypoint lies near the object: its box grown
    by ``margin`` × its size sideways and downwards, ``margin_up`` × upwards (at least 24 px
    sideways and down). Objects rest on surfaces, which the image shows around and below
    them; above them is mostly the background, another plane."""
    conf = conf or confs["local"]
    ys, xs = np.nonzero(src_mask)
    if len(xs) == 0:
        return Warp("homography-local", None, 0, False, "empty object mask")
    x0, y0, x1, y1 = xs.min(), ys.min(), xs.max(), ys.max()
    mx = max(conf["margin"] * (x1 - x0), 24)
    my = max(conf["margin"] * (y1 - y0), 24)
    p = src_kp[matches[:, 0]]
    up = conf["margin_up"] * (y1 - y0)
    near = (p[:, 0] >= x0 - mx) & (p[:, 0] <= x1 + mx) & (p[:, 1] >= y0 - up) & (p[:, 1] <= y1 + my)
    sel = matches[near]
    return estimate(src_kp[sel[:, 0]], dst_kp[sel[:, 1]], conf, image_size, (x0 - mx, y0 - up, x1 + mx, y1 + my),
                    mode="homography-local")

