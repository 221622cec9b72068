"""Ground truth from a generated pair's depth maps and poses: frame matching, and which changed
objects' places the reference shows.

View overlap of query frame q with target frame t: the share of q's pixels (sampled on a grid)
whose surface point, back-projected with q's depth, lands inside frame t and is visible there
(t's depth at that pixel agrees within 3 %). The **best-overlap neighbourhood** of q is every t
with overlap ≥ 0.8 × the best overlap of q; a match is correct when it falls in it.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from annotator.geometry import PinholeCamera, backproject_depth, project

NEIGHBOURHOOD_FRACTION = 0.8


def instance_map(pair: Path, rec: str, i: int) -> np.ndarray:
    """A generated pair's exact instance ids of frame i of recording ``rec``."""
    return cv2.imread(str(pair / "gt" / "instance" / rec / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)


def depth_map(pair: Path, rec: str, i: int) -> np.ndarray:
    """A generated pair's exact depth (metres, 0 = none) of frame i of recording ``rec``."""
    d = cv2.imread(str(pair / "gt" / "depth" / rec / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
    return d.astype(np.float32) / 1000.0


def overlap_matrix(pair: Path, query_rec: str, target_rec: str, step: int = 8) -> np.ndarray:
    """(T_q, T_t) view overlaps in [0, 1]."""
    cams = json.loads((pair / "gt" / "cameras.json").read_text())
    camera = PinholeCamera.from_dict(cams["camera"])
    Pq, Pt = np.array(cams[query_rec]), np.array(cams[target_rec])
    depth_t = np.stack([depth_map(pair, target_rec, j) for j in range(len(Pt))])
    H, W = depth_t.shape[1:]
    out = np.zeros((len(Pq), len(Pt)))
    Rt, tt = Pt[:, :3, :3], Pt[:, :3, 3]
    for i in range(len(Pq)):
        pts = backproject_depth(camera, Pq[i], depth_map(pair, query_rec, i))[::step, ::step].reshape(-1, 3)
        pts = pts[np.isfinite(pts).all(1)]
        pc = np.einsum("tij,pj->tpi", Rt, pts) + tt[:, None]
        z = pc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = np.round(camera.fx * pc[..., 0] / z + camera.cx).astype(np.int64)
            y = np.round(camera.fy * pc[..., 1] / z + camera.cy).astype(np.int64)
        inside = (z > 0.05) & (x >= 0) & (x < W) & (y >= 0) & (y < H)
        xs, ys = np.clip(x, 0, W - 1), np.clip(y, 0, H - 1)
        dt = depth_t[np.arange(len(Pt))[:, None], ys, xs]
        visible = inside & (np.abs(dt - z) < 0.03 * z)
        out[i] = visible.mean(1)
    return out


def neighbourhoods(overlap: np.ndarray) -> list[set[int]]:
    best = overlap.max(1, keepdims=True)
    return [set(np.flatnonzero(row >= NEIGHBOURHOOD_FRACTION * b[0]).tolist()) for row, b in zip(overlap, best)]


def reference_shows(pair: Path, meta: dict) -> dict[int, bool]:
    """Per changed object, whether some reference frame shows its place: a disappeared object is in the
    reference (the generator places it where both recordings look); an appeared one's place is shown where
    its 3-D box centre projects into a reference frame with nothing in front of it (the reference's depth
    there at least 97 % of the centre's). Where no reference frame shows it, no comparison of the videos
    can tell that it appeared — a person with the two videos could not either."""
    cams = json.loads((pair / "gt" / "cameras.json").read_text())
    camera = PinholeCamera.from_dict(cams["camera"])
    changed = [o for o in meta["objects"] if o["change"]]
    centres = np.array([(np.array(o["box_min"]) + np.array(o["box_max"])) / 2 for o in changed]).reshape(-1, 3)
    shown = np.array([o["change"] == "disappeared" for o in changed])
    for i, P in enumerate(np.array(cams["reference"])):
        if shown.all():
            break
        uv, z = project(camera, P, centres)
        x, y = np.round(uv[:, 0]).astype(np.int64), np.round(uv[:, 1]).astype(np.int64)
        inside = (z > 0.05) & (x >= 0) & (x < camera.width) & (y >= 0) & (y < camera.height)
        if not inside[~shown].any():
            continue
        depth = depth_map(pair, "reference", i)
        behind = depth[np.clip(y, 0, camera.height - 1), np.clip(x, 0, camera.width - 1)]
        shown |= inside & ((behind == 0) | (behind >= 0.97 * z))
    return {int(o["id"]): bool(s) for o, s in zip(changed, shown)}
