"""Every warp of one object from a target frame into a query frame, and ``auto``: per object and
frame the most reliable available mode, with the reason.

Rule, by parallax (the angle the target and query cameras subtend at the object), measured on
generated pairs (``annotate eval matching``): up to 3° a homography is as good as exact (local,
then global first); from 3° to 15° the plane through the object's triangulated points is first;
beyond 15° 2-D warps break down and the visual hull is first. Without 3-D points on the object
only the homographies compete. Nothing reliable → no mask (flagged)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from annotator.geometry import camera_centre
from annotator.warps import colmap
from annotator.reconstruction.model import Model3D
from annotator.warps.homography import Warp, global_warp, local_warp

PLANE_MIN_ANGLE_DEG = 3.0
HULL_MIN_ANGLE_DEG = 15.0


@dataclass
class ObjectWarp:
    mode: str
    mask: np.ndarray | None  # the object's mask in the query frame
    reliable: bool
    reason: str


def _from_warp(w: Warp, t_mask: np.ndarray, size) -> ObjectWarp:
    return ObjectWarp(w.mode, w.warp_mask(t_mask, size) if w.H is not None and w.reliable else None, w.reliable,
                      w.reason)


def object_warps(conf: dict, target_kp, query_kp, matches: np.ndarray, t_frame: int, t_mask: np.ndarray,
                 q_frame: int, size, model: Model3D | None, target: str,
                 hull: tuple[colmap.Hull | None, str]) -> dict[str, ObjectWarp]:
    """``matches``: (target keypoint, query keypoint) index pairs of the two frames; ``hull``: the object's
    ``colmap.carve_hull`` (used with a ``model``)."""
    out = {"homography-global": _from_warp(global_warp(target_kp, query_kp, matches, size), t_mask, size),
           "homography-local": _from_warp(local_warp(target_kp, query_kp, matches, t_mask, size), t_mask, size)}
    if model is not None:
        out["colmap-plane"] = _from_warp(colmap.plane_warp(conf, model, target, t_frame, target_kp, t_mask, q_frame),
                                         t_mask, size)
        mask, why = colmap.hull_mask(model, hull, q_frame)
        out["colmap-hull"] = ObjectWarp("colmap-hull", mask, mask is not None, why)
        ids = model.object_points(target, t_frame, target_kp, t_mask) if model.ok else np.zeros(0, int)
        angle = viewing_angle(model, ids, target, t_frame, q_frame)
    else:
        angle = None
    out["auto"] = choose(out, angle)
    return out


def viewing_angle(model: Model3D, ids: np.ndarray, target: str, t_frame: int, q_frame: int) -> float | None:
    """Degrees between the directions from the object to the target and the query camera."""
    if len(ids) == 0 or not (model.registered(target, t_frame) and model.registered("query", q_frame)):
        return None
    c = model.points[np.unique(ids)].mean(0)
    rays = [camera_centre(model.poses[target][t_frame]) - c, camera_centre(model.poses["query"][q_frame]) - c]
    cos = rays[0] @ rays[1] / (np.linalg.norm(rays[0]) * np.linalg.norm(rays[1]))
    return float(np.degrees(np.arccos(np.clip(cos, -1, 1))))


def choose(cands: dict[str, ObjectWarp], angle: float | None) -> ObjectWarp:
    homographies = ["homography-local", "homography-global"]
    if angle is None:
        why, order = "no 3-D points on the object", homographies
    elif angle > HULL_MIN_ANGLE_DEG:
        why, order = f"views {angle:.0f}° apart", ["colmap-hull", "colmap-plane"] + homographies
    elif angle > PLANE_MIN_ANGLE_DEG:
        why, order = f"views {angle:.0f}° apart", ["colmap-plane", "colmap-hull"] + homographies
    else:
        why, order = f"views {angle:.1f}° apart", homographies + ["colmap-plane", "colmap-hull"]
    for mode in order:
        c = cands.get(mode)
        if c is not None and c.reliable and c.mask is not None:
            return ObjectWarp("auto", c.mask, True, f"{mode}: {why}; {c.reason}")
    reasons = "; ".join(f"{k}: {v.reason}" for k, v in cands.items())
    return ObjectWarp("auto", None, False, "no reliable warp: " + reasons)
