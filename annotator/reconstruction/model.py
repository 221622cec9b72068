"""The reconstruction as the stages use it: poses per recording and working frame, the 3-D points and which
keypoints observe them, in OpenCV conventions; read from pycolmap, saved and loaded as the stage's cache."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from annotator.geometry import PinholeCamera, colmap_to_opencv_pixels
from annotator.io.atomic import write_json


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




def cam_from_world(image) -> np.ndarray:
    T = np.eye(4)
    T[:3] = image.cam_from_world().matrix()
    return T



def from_pycolmap(rec_model, names: dict[str, tuple[str, int]], size: tuple[int, int]) -> Model3D:
    """A pycolmap reconstruction as a :class:`Model3D` (``names``: image name -> (recording, working frame);
    ``size``: the working frames' (w, h))."""
    cam = next(iter(rec_model.cameras.values()))
    K = cam.calibration_matrix()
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
        model.poses.setdefault(rec, {})[i] = cam_from_world(image)
        kp, pt = [], []
        for k, p2d in enumerate(image.points2D):
            if p2d.has_point3D():
                kp.append(k)
                pt.append(index[p2d.point3D_id])
        model.observations[(rec, i)] = (np.array(kp, int), np.array(pt, int))
    return model



def save(work: Path, model: Model3D, key: dict) -> Model3D:
    obs_keys = [f"{r}/{i}" for (r, i) in model.observations]
    np.savez(work / "model.npz", points=model.points,
             **{f"kp:{k}": v[0] for k, v in zip(obs_keys, model.observations.values())},
             **{f"pt:{k}": v[1] for k, v in zip(obs_keys, model.observations.values())})
    write_json(work / "model.json", {
        "key": key, "ok": model.ok, "reason": model.reason, "camera": model.camera.to_dict() if model.camera else None,
        "poses": {rec: {str(i): T.tolist() for i, T in d.items()} for rec, d in model.poses.items()}})
    return model


def load(work: Path) -> Model3D:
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

