"""Nuisances that are not change: lighting differences between recordings and sensor effects
(motion blur, noise, compression). Ground truth is never affected by them."""

from __future__ import annotations

import cv2
import numpy as np

from annotator.geometry import PinholeCamera, project
from annotator.synth.render import Lighting


def random_lighting(rng: np.random.Generator, room_size: np.ndarray, base: Lighting | None,
                    change: float) -> Lighting:
    """A recording's lighting: ``base`` varied by ``change`` in [0, 1] (exposure, colour
    temperature, sun and lamp direction); a fresh random lighting when ``base`` is None."""
    if base is None:
        return Lighting(
            ambient=float(rng.uniform(0.4, 0.55)),
            sun_direction=tuple(float(x) for x in (rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), -1.0)),
            sun=float(rng.uniform(0.2, 0.4)),
            lamp_position=(float(room_size[0] * rng.uniform(0.3, 0.7)), float(room_size[1] * rng.uniform(0.3, 0.7)),
                           float(room_size[2] - 0.3)),
            lamp=float(rng.uniform(0.3, 0.6)), lamp_range=float(rng.uniform(2.5, 4.0)),
        )
    warm = rng.uniform(-1, 1) * change
    return Lighting(
        ambient=float(np.clip(base.ambient + rng.uniform(-0.1, 0.1) * change, 0.3, 0.65)),
        sun_direction=tuple(float(x) for x in np.array(base.sun_direction) + [*rng.uniform(-0.8, 0.8, 2) * change, 0]),
        sun=float(np.clip(base.sun + rng.uniform(-0.2, 0.2) * change, 0.05, 0.5)),
        lamp_position=tuple(float(p + d) for p, d in zip(base.lamp_position, [*rng.uniform(-1.5, 1.5, 2) * change, 0])),
        lamp=float(np.clip(base.lamp + rng.uniform(-0.25, 0.25) * change, 0.1, 0.7)),
        lamp_range=base.lamp_range,
        exposure=float(np.exp(rng.uniform(-0.35, 0.35) * change)),
        white_balance=(float(1 + 0.15 * warm), 1.0, float(1 - 0.15 * warm)),
    )


def motion_blur(rgb: np.ndarray, camera: PinholeCamera, pose: np.ndarray, next_pose: np.ndarray,
                depth: np.ndarray, shutter: float) -> np.ndarray:
    """Linear blur along the image motion of the central scene point over ``shutter`` of the
    inter-frame interval (a global approximation of camera-motion blur)."""
    if shutter <= 0:
        return rgb
    h, w = depth.shape
    d = float(np.median(depth[h // 3:2 * h // 3, w // 3:2 * w // 3]))
    centre_cam = np.array([0.0, 0.0, d])
    world = np.linalg.inv(pose)[:3, :3] @ centre_cam + np.linalg.inv(pose)[:3, 3]
    uv, _ = project(camera, next_pose, world[None])
    motion = (uv[0] - [camera.cx, camera.cy]) * shutter
    length = float(np.linalg.norm(motion))
    if not np.isfinite(length) or length < 1.0:
        return rgb
    k = int(np.ceil(length)) | 1
    kernel = np.zeros((k, k), np.float32)
    c = k // 2
    direction = motion / length
    for s in np.linspace(-length / 2, length / 2, 4 * k):
        x, y = c + s * direction
        kernel[int(round(y)), int(round(x))] += 1
    return cv2.filter2D(rgb, -1, kernel / kernel.sum(), borderType=cv2.BORDER_REFLECT)


def sensor(rgb: np.ndarray, rng: np.random.Generator, noise_std: float, jpeg_quality: int) -> np.ndarray:
    """Float RGB in [0, 1] → uint8 with Gaussian read noise (σ in 8-bit levels) and JPEG
    compression at ``jpeg_quality`` (0 = none; stands in for a video codec's artefacts)."""
    img = rgb * 255.0
    if noise_std > 0:
        img = img + rng.normal(0, noise_std, img.shape)
    img = np.clip(img + 0.5, 0, 255).astype(np.uint8)
    if jpeg_quality > 0:
        ok, buf = cv2.imencode(".jpg", img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1]
    return np.ascontiguousarray(img)
