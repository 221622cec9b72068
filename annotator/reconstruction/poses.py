"""Camera poses against a reconstruction: a frame's 2-D/3-D correspondences by descriptor matching, and its
absolute pose by RANSAC PnP (pycolmap), in OpenCV's pixel convention."""

from __future__ import annotations

import numpy as np

from annotator.geometry import PinholeCamera, opencv_to_colmap_pixels
from annotator.matching import match
from annotator.matching.features import FeatureSet
from annotator.reconstruction.model import Model3D
from annotator.signals import import_pycolmap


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

