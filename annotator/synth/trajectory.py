"""Smooth camera paths through the free centre of a room, looking out at the furniture.

A path sweeps an ellipse around the room centre (start angle, direction, radius, height and
gaze all differ between recordings); the auxiliary path replays the query path with a smooth
random perturbation and its own, unsynchronised speed profile.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from annotator.geometry import look_at


@dataclass
class PathSpec:
    centre: tuple[float, float]
    radius: tuple[float, float]  # ellipse semi-axes (m)
    start: float  # start angle (rad)
    sweep: float  # signed swept angle (rad)
    height: float  # mean camera height (m)
    height_wobble: float
    gaze_offset: float  # gaze angle relative to the outward radial direction (rad)
    gaze_height: float  # height of the looked-at points (m)
    gaze_distance: float  # how far beyond the camera the looked-at point lies (m)
    speed_wobble: float  # non-uniform speed along the path (0 = uniform)
    roll: float  # peak camera roll (rad)
    phase: float  # phase of the wobbles

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


def random_path(rng: np.random.Generator, room_size: np.ndarray, sweep_deg: float) -> PathSpec:
    free = 0.5 * room_size[:2] - 1.35  # the furniture band along the walls is ~1 m deep
    return PathSpec(
        centre=(float(room_size[0] / 2 + rng.uniform(-0.2, 0.2)), float(room_size[1] / 2 + rng.uniform(-0.2, 0.2))),
        radius=(float(rng.uniform(0.35, 1.0) * max(free[0], 0.4)), float(rng.uniform(0.35, 1.0) * max(free[1], 0.4))),
        start=float(rng.uniform(0, 2 * np.pi)),
        sweep=float(np.radians(sweep_deg) * rng.choice([-1, 1])),
        height=float(rng.uniform(1.5, 1.75)),
        height_wobble=float(rng.uniform(0.0, 0.08)),
        gaze_offset=float(rng.uniform(-0.35, 0.35)),
        gaze_height=float(rng.uniform(0.55, 0.85)),
        gaze_distance=float(rng.uniform(1.6, 2.4)),
        speed_wobble=float(rng.uniform(0.0, 0.5)),
        roll=float(rng.uniform(0.0, 0.04)),
        phase=float(rng.uniform(0, 2 * np.pi)),
    )


def varied_path(rng: np.random.Generator, base: PathSpec, amount: float, room_size: np.ndarray) -> PathSpec:
    """Another recording's path: ``amount`` in [0, 1] scales how different the viewpoints are
    (1: start up to 90° away, possibly the reverse direction, other height, radius and gaze)."""
    free = 0.5 * room_size[:2] - 1.35
    reverse = rng.random() < 0.5 * amount
    start = base.start + rng.uniform(-1, 1) * amount * np.pi / 2
    sweep = -base.sweep if reverse else base.sweep
    if reverse:
        start += base.sweep  # travel the same arc the other way round
    return PathSpec(
        centre=base.centre,
        radius=tuple(float(np.clip(r + rng.uniform(-0.5, 0.5) * amount, 0.25, max(f, 0.4)))
                     for r, f in zip(base.radius, free)),
        start=float(start), sweep=float(sweep),
        height=float(np.clip(base.height + rng.uniform(-0.25, 0.25) * amount, 1.45, 1.95)),
        height_wobble=float(rng.uniform(0.0, 0.08)),
        gaze_offset=float(np.clip(base.gaze_offset + rng.uniform(-0.5, 0.5) * amount, -0.6, 0.6)),
        gaze_height=float(np.clip(base.gaze_height + rng.uniform(-0.2, 0.2) * amount, 0.45, 1.0)),
        gaze_distance=float(base.gaze_distance + rng.uniform(-0.4, 0.4) * amount),
        speed_wobble=float(rng.uniform(0.0, 0.5)),
        roll=float(rng.uniform(0.0, 0.04)),
        phase=float(rng.uniform(0, 2 * np.pi)),
    )


def _progress(n: int, wobble: float, phase: float) -> np.ndarray:
    """Monotone path parameter in [0, 1] for n frames, with a non-uniform speed."""
    s = np.linspace(0, 1, n)
    w = s + wobble / (2 * np.pi * 1.5) * np.sin(2 * np.pi * 1.5 * s + phase)
    w -= w[0]
    return w / w[-1] if n > 1 else s


def poses(spec: PathSpec, n_frames: int, perturbation: float = 0.0,
          rng: np.random.Generator | None = None) -> np.ndarray:
    """``cam_from_world`` (n, 4, 4) along the path; ``perturbation`` (m) adds smooth random
    offsets to positions and gaze points (the auxiliary recording)."""
    s = _progress(n_frames, spec.speed_wobble, spec.phase)
    a = spec.start + spec.sweep * s
    cx, cy = spec.centre
    eye = np.stack([cx + spec.radius[0] * np.cos(a), cy + spec.radius[1] * np.sin(a),
                    spec.height + spec.height_wobble * np.sin(2 * np.pi * 2 * s + spec.phase)], 1)
    g = a + spec.gaze_offset + 0.15 * np.sin(2 * np.pi * s + spec.phase)
    target = np.stack([eye[:, 0] + spec.gaze_distance * np.cos(g), eye[:, 1] + spec.gaze_distance * np.sin(g),
                       spec.gaze_height + 0.1 * np.sin(2 * np.pi * 1.3 * s + spec.phase)], 1)
    if perturbation > 0:
        rng = rng or np.random.default_rng(0)
        for arr, amp in ((eye, perturbation), (target, 1.5 * perturbation)):
            freq = rng.uniform(0.5, 2.0, (3, 3))
            ph = rng.uniform(0, 2 * np.pi, (3, 3))
            wob = np.sum(np.sin(2 * np.pi * freq[None] * s[:, None, None] + ph[None]), 2) / 3
            arr += amp * wob * np.array([1, 1, 0.5])
    roll = spec.roll * np.sin(2 * np.pi * 0.7 * s + spec.phase)
    return np.stack([look_at(e, t, roll=r) for e, t, r in zip(eye, target, roll)])
