"""An independent reference for the renderer: brute-force ray casting of convex solids by
Cyrus–Beck clipping against their half-spaces (no rasterization, no per-face inside tests)."""

from __future__ import annotations

import numpy as np

from annotator.geometry import PinholeCamera
from annotator.synth.primitives import Solid

NEAR = 0.05


def raycast(camera: PinholeCamera, cam_from_world: np.ndarray, solids: list[Solid]):
    """Depth (camera z) and instance id of the first surface along every pixel ray."""
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    rays = camera.pixel_rays().reshape(-1, 3)  # camera frame, z = 1: parameter = depth
    depth = np.full(len(rays), np.inf)
    inst = np.zeros(len(rays), np.int32)
    for s in solids:
        n, c = s.half_spaces()  # world: n @ x <= c
        n_cam = n @ R.T
        c_cam = c + n_cam @ t  # camera frame half-spaces
        denom = rays @ n_cam.T  # (P, F)
        with np.errstate(divide="ignore", invalid="ignore"):
            tt = c_cam[None] / denom
        if s.inside_out:  # the camera is inside: the ray leaves the half-space where denom > 0
            hit_t = np.where(denom > 0, tt, np.inf).min(1)
            hit = np.isfinite(hit_t) & (c_cam.min() > 0)
        else:
            enter = np.where(denom < 0, tt, -np.inf).max(1)
            leave = np.where(denom > 0, tt, np.inf).min(1)
            parallel_out = ((denom == 0) & (c_cam[None] < 0)).any(1)
            hit_t = enter
            hit = (enter <= leave) & ~parallel_out & np.isfinite(enter)
        hit &= hit_t > NEAR
        closer = hit & (hit_t < depth)
        depth[closer] = hit_t[closer]
        inst[closer] = s.instance
    return depth.reshape(camera.height, camera.width), inst.reshape(camera.height, camera.width)
