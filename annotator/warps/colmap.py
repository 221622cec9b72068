"""3-D warps through the reconstruction: map an object from target frames into a query frame.

* ``colmap-plane``: the homography induced by the plane fitted to the object's triangulated
  points (right for flat objects, a first-order answer for others);
* ``colmap-hull``: a visual hull carved on a voxel grid bounded by the object's triangulated
  points, from its masks in several registered target frames, projected into the query camera
  (right for box-like objects seen from distant views, where any single 2-D warp is wrong).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from annotator.geometry import project
from annotator.ingest import keyframe_indices
from annotator.reconstruction.model import Model3D
from annotator.warps.homography import Warp

confs = {"default": {"plane_min_points": 6, "support_px": 12, "hull_grid": 40, "hull_frames": 8, "hull_margin": 0.5}}


def plane_warp(conf: dict, model: Model3D, target: str, t_frame: int, t_keypoints: np.ndarray,
               t_mask: np.ndarray, q_frame: int) -> Warp:
    """Homography induced by the plane through the object's triangulated points."""
    mode = "colmap-plane"
    if not (model.ok and model.registered(target, t_frame) and model.registered("query", q_frame)):
        return Warp(mode, None, 0, False, model.reason if not model.ok else "frame not registered")
    ids = np.unique(model.object_points(target, t_frame, t_keypoints, t_mask))
    support = ""
    if len(ids) < conf["plane_min_points"]:  # a thin object: fit it with its immediate support
        k = 2 * conf["support_px"] + 1
        grown = cv2.dilate(t_mask.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
        ids = np.unique(model.object_points(target, t_frame, t_keypoints, grown))
        support = f" (object + {conf['support_px']} px around it)"
    if len(ids) < conf["plane_min_points"]:
        return Warp(mode, None, len(ids), False,
                    f"{len(ids)} triangulated points{support} (< {conf['plane_min_points']})")
    Ta, Tq = model.poses[target][t_frame], model.poses["query"][q_frame]
    pts_a = model.points[ids] @ Ta[:3, :3].T + Ta[:3, 3]
    c = np.median(pts_a, 0)
    _, _, vt = np.linalg.svd(pts_a - c)
    n = vt[2]
    d = float(n @ c)
    if abs(d) < 1e-3 * np.linalg.norm(c):
        return Warp(mode, None, len(ids), False, "the fitted plane passes through the camera")
    T = Tq @ np.linalg.inv(Ta)  # query_from_target
    K = model.camera.K
    H = K @ (T[:3, :3] + np.outer(T[:3, 3], n) / d) @ np.linalg.inv(K)
    if not np.all(np.isfinite(H)) or abs(H[2, 2]) < 1e-12:
        return Warp(mode, None, len(ids), False, "non-finite plane homography")
    return Warp(mode, H / H[2, 2], len(ids), True, f"plane through {len(ids)} points{support}")


@dataclass
class Hull:
    """An object's visual hull: the centres of the voxels its masks left, and the grid's step."""

    voxels: np.ndarray  # (N, 3) world points
    step: float


def carve_hull(conf: dict, model: Model3D, views: list[tuple[str, int, np.ndarray, np.ndarray]]
               ) -> tuple[Hull | None, str]:
    """Visual hull of an object carved from its masks in registered ``views`` [(recording, frame,
    keypoints, mask)] — from every recording that holds it, for wide baselines: (hull or None, how it was carved
    or why not). It does not depend on the query frame, so an object's hull is carved once and projected into
    each (``hull_mask``)."""
    if not model.ok:
        return None, model.reason
    views = [v for v in views if model.registered(v[0], v[1])]
    if len(views) > conf["hull_frames"]:
        views = [views[k] for k in keyframe_indices(len(views), conf["hull_frames"])]
    if len(views) < 2:
        return None, f"object segmented in {len(views)} registered frames (< 2)"
    ids = np.unique(np.concatenate([model.object_points(r, f, kp, mk) for r, f, kp, mk in views]))
    if len(ids) < 4:
        return None, f"{len(ids)} triangulated object points (< 4)"
    pts = model.points[ids]
    lo, hi = np.percentile(pts, 5, 0), np.percentile(pts, 95, 0)
    pad = conf["hull_margin"] * np.maximum(hi - lo, 1e-3) + 1e-3
    lo, hi = lo - pad, hi + pad
    g = conf["hull_grid"]
    axes = [np.linspace(lo[k], hi[k], g) for k in range(3)]
    voxels = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    keep = np.ones(len(voxels), bool)
    for r, f, _, mk in views:
        uv, z = project(model.camera, model.poses[r][f], voxels)
        x, y = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
        h, w = mk.shape
        inside = (z > 0) & (x >= 0) & (x < w) & (y >= 0) & (y < h)
        ok = np.zeros(len(voxels), bool)
        ok[inside] = mk[y[inside], x[inside]]
        keep &= ok | ~inside  # a view that does not see the voxel cannot carve it
    if not keep.any():
        return None, "the masks carve the hull away (inconsistent masks or poses)"
    recs = sorted({v[0] for v in views})
    return (Hull(voxels[keep], float(np.max((hi - lo) / (g - 1)))),
            f"hull of {int(keep.sum())} voxels from {len(views)} views ({', '.join(recs)})")


def hull_mask(model: Model3D, hull: tuple[Hull | None, str], q_frame: int) -> tuple[np.ndarray | None, str]:
    """A ``carve_hull`` result projected into query frame ``q_frame``: (mask or None, reason)."""
    if not (model.ok and model.registered("query", q_frame)):
        return None, model.reason if not model.ok else "query frame not registered"
    carved, why = hull
    if carved is None:
        return None, why
    uv, z = project(model.camera, model.poses["query"][q_frame], carved.voxels)
    front = z > 0.01
    radii = np.maximum(np.ceil(0.6 * model.camera.fx * carved.step / z[front]).astype(int), 1)
    return discs(uv[front], radii, (model.camera.height, model.camera.width)), why


DILATE_MAX_RADIUS = 32  # larger discs are drawn one by one: a dilation's cost grows with its radius


def discs(centres: np.ndarray, radii: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The union of filled discs (``cv2.circle`` of each radius at each rounded centre) as a (H, W) bool
    mask: centres of one radius are marked on a canvas padded by that radius and dilated by that disc, one
    dilation per distinct radius instead of one drawing call per disc (a hull projects ~10^4 voxels). Discs
    wider than ``DILATE_MAX_RADIUS`` (voxels close to the camera) are drawn with ``cv2.circle``: dilating by
    a disc hundreds of pixels wide, on a canvas padded by as much, would take minutes."""
    h, w = shape
    xy = np.round(centres).astype(np.int64).reshape(-1, 2)
    radii = np.asarray(radii).reshape(-1)
    drawn = np.zeros(shape, np.uint8)
    for (x, y), r in zip(xy[radii > DILATE_MAX_RADIUS], radii[radii > DILATE_MAX_RADIUS]):
        cv2.circle(drawn, (int(x), int(y)), int(r), 1, -1)
    out = drawn > 0
    for r in np.unique(radii[radii <= DILATE_MAX_RADIUS]):
        r = int(r)
        sel = xy[radii == r] + r  # canvas coordinates
        keep = (sel[:, 0] >= 0) & (sel[:, 0] < w + 2 * r) & (sel[:, 1] >= 0) & (sel[:, 1] < h + 2 * r)
        canvas = np.zeros((h + 2 * r, w + 2 * r), np.uint8)
        canvas[sel[keep, 1], sel[keep, 0]] = 1
        disc = cv2.circle(np.zeros((2 * r + 1, 2 * r + 1), np.uint8), (r, r), r, 1, -1)
        out |= cv2.dilate(canvas, disc, borderType=cv2.BORDER_CONSTANT, borderValue=0)[r:r + h, r:r + w] > 0
    return out

