"""Camera model and coordinate transforms: the one place that fixes the conventions.

Conventions used everywhere in the project:

* World frame: right-handed, z up, metres.
* Camera frame: OpenCV (x right, y down, z forward).
* Poses are stored as ``cam_from_world`` 4×4 matrices (``X_cam = R X_world + t``).
* Pixels: OpenCV convention, the centre of the top-left pixel is (0, 0); pixel (row i, col j)
  has centre (x=j, y=i). COLMAP uses (0.5, 0.5) for that centre: convert with
  :func:`opencv_to_colmap_pixels` at the boundary, nowhere else.
* Depth maps hold the camera-frame z (not the ray length) in metres; 0 means "no surface".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PinholeCamera:
    """Pinhole intrinsics of an image of ``width`` × ``height`` pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float) -> "PinholeCamera":
        """Square pixels, principal point at the image centre."""
        f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2)
        return cls(f, f, (width - 1) / 2, (height - 1) / 2, width, height)

    def scaled(self, width: int, height: int) -> "PinholeCamera":
        """The same camera seen at another resolution (pixel-centre convention kept)."""
        sx, sy = width / self.width, height / self.height
        return PinholeCamera(
            self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5,
            width, height,
        )

    def to_dict(self) -> dict:
        return {"model": "PINHOLE", "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
                "width": self.width, "height": self.height}

    @classmethod
    def from_dict(cls, d: dict) -> "PinholeCamera":
        return cls(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]),
                   int(d["width"]), int(d["height"]))

    def pixel_rays(self) -> np.ndarray:
        """Camera-frame ray directions with z = 1 for every pixel centre, shape (H, W, 3)."""
        x = (np.arange(self.width) - self.cx) / self.fx
        y = (np.arange(self.height) - self.cy) / self.fy
        rays = np.empty((self.height, self.width, 3))
        rays[..., 0] = x[None, :]
        rays[..., 1] = y[:, None]
        rays[..., 2] = 1.0
        return rays


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0), roll: float = 0.0) -> np.ndarray:
    """``cam_from_world`` of a camera at ``eye`` looking at ``target`` (OpenCV axes)."""
    eye = np.asarray(eye, float)
    forward = np.asarray(target, float) - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.asarray(up, float))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    if roll:
        c, s = np.cos(roll), np.sin(roll)
        right, down = c * right + s * down, -s * right + c * down
    R = np.stack([right, down, forward])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ eye
    return T


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4×4 rigid transform to (..., 3) points."""
    return points @ T[:3, :3].T + T[:3, 3]


def camera_centre(cam_from_world: np.ndarray) -> np.ndarray:
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    return -R.T @ t


def project(camera: PinholeCamera, cam_from_world: np.ndarray, points_world: np.ndarray):
    """Project (N, 3) world points: returns (N, 2) pixel coordinates and (N,) camera depth."""
    pc = transform_points(cam_from_world, points_world)
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([camera.fx * pc[:, 0] / z + camera.cx, camera.fy * pc[:, 1] / z + camera.cy], 1)
    return uv, z


def backproject_depth(camera: PinholeCamera, cam_from_world: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """World points (H, W, 3) of every pixel of a depth map (NaN where depth is 0)."""
    pts_cam = camera.pixel_rays() * np.where(depth > 0, depth, np.nan)[..., None]
    world_from_cam = np.linalg.inv(cam_from_world)
    return transform_points(world_from_cam, pts_cam)


def opencv_to_colmap_pixels(uv: np.ndarray) -> np.ndarray:
    return np.asarray(uv, float) + 0.5


def colmap_to_opencv_pixels(uv: np.ndarray) -> np.ndarray:
    return np.asarray(uv, float) - 0.5
