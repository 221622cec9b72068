"""COLMAP-based warps (pycolmap): map an object from target frames into a query frame through 3-D.

Reconstruction: keyframes of every recording go into one model, built from the project's own
feature cache (keypoints written to a COLMAP database, matches from our matcher) on an explicit
pair list — a temporal window within each recording plus retrieval top-k across recordings,
never exhaustive. The other frames are registered by absolute pose against the keyframes'
3-D points. Intrinsics come from the user when given (fixed in bundle adjustment), else COLMAP
estimates them.

Object warps:
* ``colmap-plane``: the homography induced by the plane fitted to the object's triangulated
  points (right for flat objects, a first-order answer for others);
* ``colmap-hull``: a visual hull carved on a voxel grid bounded by the object's triangulated
  points, from its masks in several registered target frames, projected into the query camera
  (right for box-like objects seen from distant views, where any single 2-D warp is wrong).
"""

from __future__ import annotations

import errno
import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from annotator.errors import CACHE_ERRORS, warn
from annotator.geometry import PinholeCamera, colmap_to_opencv_pixels, opencv_to_colmap_pixels, project
from annotator.io.atomic import atomic_dir, mount_point, write_json
from annotator.ingest import FrameSet, keyframe_indices, keyframes_within
from annotator.matching import match
from annotator.matching.features import FeatureSet
from annotator.matching.retrieval import RetrievalIndex
from annotator.signals import import_pycolmap
from annotator.warps.homography import Warp

confs = {"default": {"match": match.confs["mnn-ratio"], "keyframes": 40, "temporal_window": 3, "cross_top_k": 5,
                     "min_pose_inliers": 15,
                     "min_registered": 0.3, "plane_min_points": 6, "support_px": 12, "hull_grid": 40,
                     "hull_frames": 8, "hull_margin": 0.5}}


@dataclass
class Model3D:
    """The reconstruction in OpenCV conventions: poses per recording and working frame."""

    ok: bool
    reason: str
    camera: PinholeCamera | None = None
    poses: dict[str, dict[int, np.ndarray]] = field(default_factory=dict)  # rec -> frame -> cam_from_world
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    observations: dict[tuple[str, int], tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    # (rec, frame) -> (keypoint indices, point indices) of its 2-D/3-D correspondences

    def registered(self, rec: str, frame: int) -> bool:
        return frame in self.poses.get(rec, {})

    def object_points(self, rec: str, frame: int, keypoints: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Indices of 3-D points seen in ``frame`` through keypoints inside ``mask``."""
        kp_idx, pt_idx = self.observations.get((rec, frame), (np.zeros(0, int), np.zeros(0, int)))
        if len(kp_idx) == 0:
            return np.zeros(0, int)
        xy = np.round(keypoints[kp_idx]).astype(int)
        h, w = mask.shape
        ok = (xy[:, 0] >= 0) & (xy[:, 0] < w) & (xy[:, 1] >= 0) & (xy[:, 1] < h)
        inside = np.zeros(len(xy), bool)
        inside[ok] = mask[xy[ok, 1], xy[ok, 0]]
        return pt_idx[inside]


@dataclass
class Inputs:
    """What the reconstruction reads: the earlier stages' artefacts for every recording."""

    frames: dict[str, FrameSet]
    features: dict[str, FeatureSet]
    retrieval: RetrievalIndex


def reconstruct(conf: dict, m: Inputs, out: Path, intrinsics: PinholeCamera | None = None,
                verbose: bool = False) -> Model3D:
    """Build (or load from ``out/colmap``) the joint model of all recordings in ``m`` (any object
    with the fields of :class:`Inputs`, e.g. the matching chain's result); when too
    few keyframes register, retry once with 1.5x the keyframes and a wider temporal window.
    Deterministic for the same inputs (seeded RANSAC and mapper, one mapper thread); the cache is
    keyed on the settings, the intrinsics and every recording's feature cache. COLMAP's own log
    lines are shown only when ``verbose``."""
    pycolmap = import_pycolmap()

    work = Path(out) / "colmap"
    key = {"conf": conf, "intrinsics": intrinsics.to_dict() if intrinsics else None,
           "features": {rec: f.key for rec, f in sorted(m.features.items())}, "retrieval": m.retrieval.key}
    if (work / "model.npz").is_file():
        try:
            if json.loads((work / "model.json").read_text()).get("key") == key:
                return _load(work)
        except CACHE_ERRORS:
            warn(f"{work}: corrupt reconstruction cache; reconstructing again")
    pycolmap.logging.minloglevel = 0 if verbose else 2
    _check_space(m, work)
    with atomic_dir(work, "colmap") as tmp:
        model = _reconstruct(conf, m, tmp / "run", intrinsics)
        if not model.ok:
            denser = dict(conf, keyframes=int(1.5 * conf["keyframes"]), temporal_window=conf["temporal_window"] + 2)
            retry = _reconstruct(denser, m, tmp / "run", intrinsics)
            model = retry if retry.ok else Model3D(False, f"{model.reason}; retry with denser keyframes: "
                                                          f"{retry.reason}")
        _save(tmp, model, key)
    return model


def _check_space(m: Inputs, work: Path) -> None:
    """COLMAP aborts the whole process (a native stack dump) where its database or model cannot be written, so a
    full disk is told before it starts: it needs less than half the features' size (the example: 2.2 MB of model
    and database beside 10 MB of features), plus 4 MiB."""
    need = sum(f.keypoints_all.nbytes + f.descriptors_all.nbytes for f in m.features.values()) // 2 + (4 << 20)
    disk = mount_point(work)
    if shutil.disk_usage(disk).free < need:
        raise OSError(errno.ENOSPC, f"the reconstruction needs about {need >> 20} MiB", str(work))


def _reconstruct(conf: dict, m: Inputs, work: Path, intrinsics: PinholeCamera | None) -> Model3D:
    pycolmap = import_pycolmap()

    shutil.rmtree(work, ignore_errors=True)  # a folder of this run's own temporary output
    (work / "images").mkdir(parents=True)
    names: dict[str, tuple[str, int]] = {}
    for rec, frame_set in m.frames.items():
        (work / "images" / rec).mkdir()
        for i in keyframes_within(len(frame_set), conf["keyframes"]):
            name = f"{rec}/{i:06d}.png"
            os.symlink(frame_set.path(i).resolve(), work / "images" / name)
            names[name] = (rec, i)
    db_path = work / "database.db"
    pycolmap.Database.open(db_path).close()
    reader = pycolmap.ImageReaderOptions()
    if intrinsics is not None:
        reader.camera_model = "PINHOLE"
        cx, cy = opencv_to_colmap_pixels([intrinsics.cx, intrinsics.cy])
        reader.camera_params = f"{intrinsics.fx},{intrinsics.fy},{cx},{cy}"
    else:
        reader.camera_model = "SIMPLE_RADIAL"
    pycolmap.import_images(db_path, work / "images", pycolmap.CameraMode.SINGLE, list(names), reader)
    db = pycolmap.Database.open(db_path)
    ids = {im.name: im.image_id for im in db.read_all_images()}
    for name, iid in ids.items():
        rec, i = names[name]
        db.write_keypoints(iid, opencv_to_colmap_pixels(m.features[rec].keypoints(i)).astype(np.float32))
    pairs = _pair_list(conf, m, names)
    for a, b in pairs:
        (ra, ia), (rb, ib) = names[a], names[b]
        mm = match.match_descriptors(conf["match"], m.features[ra].descriptors(ia),
                                     m.features[rb].descriptors(ib))
        db.write_matches(ids[a], ids[b], mm.astype(np.uint32))
    db.close()
    (work / "pairs.txt").write_text("\n".join(f"{a} {b}" for a, b in pairs))
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = 0
    pycolmap.set_random_seed(0)
    pycolmap.verify_matches(db_path, work / "pairs.txt", verification)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = 1  # more threads make the registered set depend on timing
    opts.random_seed = 0
    opts.mapper.abs_pose_min_num_inliers = conf["min_pose_inliers"]
    opts.min_num_matches = conf["min_pose_inliers"]
    if intrinsics is not None:
        opts.ba_refine_focal_length = opts.ba_refine_principal_point = opts.ba_refine_extra_params = False
    models = pycolmap.incremental_mapping(db_path, work / "images", work / "sparse", options=opts)
    if not models:
        return Model3D(False, "COLMAP found no initial pair (too few verified matches)")
    rec_model = max(models.values(), key=lambda r: r.num_reg_images())
    share = rec_model.num_reg_images() / len(names)
    if share < conf["min_registered"]:
        return Model3D(False, f"only {share:.0%} of the keyframes registered")
    registered = {rec for name, (rec, _) in names.items()
                  if name in {im.name for im in rec_model.images.values() if im.has_pose}}
    unregistered = sorted(set(m.frames) - registered)
    if unregistered:
        return Model3D(False, f"no keyframe of {', '.join(unregistered)} registered")
    model = _convert(rec_model, names, m)
    _register_remaining(conf, rec_model, model, m)
    return model


def _pair_list(conf: dict, m: Inputs, names: dict[str, tuple[str, int]]) -> list[tuple[str, str]]:
    by_rec: dict[str, list[str]] = {}
    for name, (rec, _) in sorted(names.items()):
        by_rec.setdefault(rec, []).append(name)
    pairs = set()
    for seq in by_rec.values():
        for a in range(len(seq)):
            for b in range(a + 1, min(a + 1 + conf["temporal_window"], len(seq))):
                pairs.add((seq[a], seq[b]))
    order = sorted(names)
    g = np.stack([m.retrieval.descriptors[names[n][0]][names[n][1]] for n in order])
    rec_of = np.array([names[n][0] for n in order])
    sim = g @ g.T
    for a in range(len(order)):
        other = np.flatnonzero(rec_of != rec_of[a])
        for b in other[np.argsort(-sim[a, other])[:conf["cross_top_k"]]]:
            pairs.add(tuple(sorted((order[a], order[b]))))
    return sorted(pairs)


def _cam_from_world(image) -> np.ndarray:
    T = np.eye(4)
    T[:3] = image.cam_from_world().matrix()
    return T


def _convert(rec_model, names: dict[str, tuple[str, int]], m: Inputs) -> Model3D:
    cam = next(iter(rec_model.cameras.values()))
    K = cam.calibration_matrix()
    size = m.frames["query"].size
    cx, cy = colmap_to_opencv_pixels(K[:2, 2])
    camera = PinholeCamera(float(K[0, 0]), float(K[1, 1]), float(cx), float(cy), *size)
    point_ids = sorted(rec_model.points3D.keys())
    index = {pid: k for k, pid in enumerate(point_ids)}
    points = np.array([rec_model.points3D[p].xyz for p in point_ids]) if point_ids else np.zeros((0, 3))
    model = Model3D(True, f"{rec_model.num_reg_images()} keyframes registered", camera, {}, points, {})
    for image in rec_model.images.values():
        if not image.has_pose:
            continue
        rec, i = names[image.name]
        model.poses.setdefault(rec, {})[i] = _cam_from_world(image)
        kp, pt = [], []
        for k, p2d in enumerate(image.points2D):
            if p2d.has_point3D():
                kp.append(k)
                pt.append(index[p2d.point3D_id])
        model.observations[(rec, i)] = (np.array(kp, int), np.array(pt, int))
    return model


def correspondences(match_conf: dict, model: Model3D, descriptors: np.ndarray,
                    observed: list[tuple[str, int, FeatureSet]]) -> tuple[np.ndarray, np.ndarray]:
    """(keypoint index, 3-D point index) pairs of one frame: its ``descriptors`` matched (``match_conf``) to those of
    the keypoints through which each of ``observed`` (recording, frame, that recording's features) sees the model's
    points."""
    kp_ids, pt_ids = [np.zeros(0, int)], [np.zeros(0, int)]
    for rec, f, feats in observed:
        kp, pt = model.observations.get((rec, f), (np.zeros(0, int), np.zeros(0, int)))
        if len(kp) == 0:
            continue
        mm = match.match_descriptors(match_conf, descriptors, feats.descriptors(f)[kp])
        kp_ids.append(mm[:, 0])
        pt_ids.append(pt[mm[:, 1]])
    return np.concatenate(kp_ids), np.concatenate(pt_ids)


def pinhole_camera(camera: PinholeCamera):
    """The pycolmap PINHOLE camera of ``camera`` (COLMAP's pixel convention)."""
    pycolmap = import_pycolmap()

    cx, cy = opencv_to_colmap_pixels([camera.cx, camera.cy])
    return pycolmap.Camera(model="PINHOLE", width=camera.width, height=camera.height,
                           params=[camera.fx, camera.fy, cx, cy])


def absolute_pose(camera, keypoints: np.ndarray, points: np.ndarray,
                  min_inliers: int) -> tuple[np.ndarray, np.ndarray] | None:
    """A frame's cam_from_world (4 × 4) from its keypoints (OpenCV pixels) and their 3-D points — RANSAC PnP,
    then refinement (pycolmap; ``camera`` a pycolmap camera) — and the inlier mask; None below ``min_inliers``."""
    pycolmap = import_pycolmap()

    if len(keypoints) < min_inliers:
        return None
    res = pycolmap.estimate_and_refine_absolute_pose(opencv_to_colmap_pixels(keypoints), points, camera)
    if res is None or res["num_inliers"] < min_inliers:
        return None
    T = np.eye(4)
    T[:3] = res["cam_from_world"].matrix()
    return T, np.asarray(res["inlier_mask"], bool)


def _register_remaining(conf: dict, rec_model, model: Model3D, m: Inputs) -> None:
    """Absolute pose of every non-keyframe against the 3-D points of its nearest keyframes."""
    cam = next(iter(rec_model.cameras.values()))
    for rec, frame_set in m.frames.items():
        keys = sorted(model.poses.get(rec, {}))
        if not keys:
            continue
        feats = m.features[rec]
        for i in range(len(frame_set)):
            if i in model.poses[rec]:
                continue
            near = sorted(keys, key=lambda k: abs(k - i))[:2]
            kp_ids, pt_ids = correspondences(conf["match"], model, feats.descriptors(i),
                                             [(rec, k, feats) for k in near])
            found = absolute_pose(cam, feats.keypoints(i)[kp_ids], model.points[pt_ids], conf["min_pose_inliers"])
            if found is None:
                continue
            model.poses[rec][i], inliers = found
            model.observations[(rec, i)] = (kp_ids[inliers], pt_ids[inliers])


def _save(work: Path, model: Model3D, key: dict) -> Model3D:
    obs_keys = [f"{r}/{i}" for (r, i) in model.observations]
    np.savez(work / "model.npz", points=model.points,
             **{f"kp:{k}": v[0] for k, v in zip(obs_keys, model.observations.values())},
             **{f"pt:{k}": v[1] for k, v in zip(obs_keys, model.observations.values())})
    write_json(work / "model.json", {
        "key": key, "ok": model.ok, "reason": model.reason, "camera": model.camera.to_dict() if model.camera else None,
        "poses": {rec: {str(i): T.tolist() for i, T in d.items()} for rec, d in model.poses.items()}})
    return model


def _load(work: Path) -> Model3D:
    meta = json.loads((work / "model.json").read_text())
    arrays = np.load(work / "model.npz")
    obs = {}
    for key in arrays.files:
        if key.startswith("kp:"):
            rec, i = key[3:].rsplit("/", 1)
            obs[(rec, int(i))] = (arrays[key], arrays["pt:" + key[3:]])
    return Model3D(meta["ok"], meta["reason"], PinholeCamera.from_dict(meta["camera"]) if meta["camera"] else None,
                   {rec: {int(i): np.array(T) for i, T in d.items()} for rec, d in meta["poses"].items()},
                   arrays["points"], obs)


# ------------------------------------------------------------------------------ object warps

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


def hull_mask(conf: dict, model: Model3D, views: list[tuple[str, int, np.ndarray, np.ndarray]],
              q_frame: int) -> tuple[np.ndarray | None, str]:
    """Visual hull of an object carved from its masks in registered ``views`` [(recording, frame,
    keypoints, mask)] — from every recording that holds it, for wide baselines — projected into
    query frame ``q_frame``: (mask or None, reason)."""
    if not (model.ok and model.registered("query", q_frame)):
        return None, model.reason if not model.ok else "query frame not registered"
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
    keep_pts = voxels[keep]
    if len(keep_pts) == 0:
        return None, "the masks carve the hull away (inconsistent masks or poses)"
    uv, z = project(model.camera, model.poses["query"][q_frame], keep_pts)
    voxel = float(np.max((hi - lo) / (g - 1)))
    front = z > 0.01
    radii = np.maximum(np.ceil(0.6 * model.camera.fx * voxel / z[front]).astype(int), 1)
    out = discs(uv[front], radii, (model.camera.height, model.camera.width))
    recs = sorted({v[0] for v in views})
    return out, f"hull of {int(keep.sum())} voxels from {len(views)} views ({', '.join(recs)})"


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


def summary(model: Model3D, frames: dict) -> dict:
    """What a person needs of a reconstruction: ok, why not, frames registered per recording."""
    return {"ok": model.ok, "reason": model.reason,
            "registered": {r: len(model.poses.get(r, {})) for r in frames},
            "frames": {r: len(f) for r, f in frames.items()},
            "camera": model.camera.to_dict() if model.camera else None}


def summary_line(s: dict) -> str:
    registered = ", ".join(f"{r} {s['registered'][r]}/{s['frames'][r]}" for r in s["frames"])
    return f"reconstruction: registered {registered}" if s["ok"] else f"reconstruction failed: {s['reason']}"
