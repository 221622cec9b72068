"""Generated pairs on a real RGB-D sweep with camera poses (``annotate synth --backdrop DIR``).

The frames, depth, poses, lighting and sensor noise are real; only the changes are made. Objects cut
out of real photos (COCO instance polygons, DAVIS masks) stand as upright cut-outs on horizontal
surfaces found in the depth, are drawn into every frame with the frame's pose, hidden where the sensor
depth says the scene is in front, and shaded like the pixels they cover. The three recordings are
stretches of the one sweep: the query the even frames of a stretch, the auxiliary its odd frames (a
path like the query's, as a second walk would be), the reference a stretch at another time that sees
the same surfaces (the depth and poses tell the overlap). Ground truth is the generator's definition:
query pixel p is change where the all-objects (auxiliary) state seen from the query camera shows a
changed object at p; the pair folder is the generator's, so ``eval labels``, ``eval model``, ``train
model`` and ``score`` take it unchanged.

Held out for evaluation (``split: test``): the last ``HELD_OUT_SHARE`` of the sweep as the query and
the window of the same length that sees most of it as the reference, with the held-out COCO photos and
DAVIS videos as the objects (``annotator.io.real_photos``); training pairs (``split: train``) never
use a frame of either window nor a held-out photo.

Layout read: 7-Scenes (``frame-NNNNNN.color.jpg`` or ``.png``, ``frame-NNNNNN.depth.png`` uint16 mm
with 0 = none, ``frame-NNNNNN.pose.txt`` 4x4 camera-to-world in metres, optional
``camera-intrinsics.txt``, else 7-Scenes' fx = fy = 585 at 640x480), the layout of ``redkitchen/``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from annotator.errors import InputError
from annotator.geometry import PinholeCamera, backproject_depth, project
from annotator.io import real_photos
from annotator.io.atomic import write_json
from annotator.io.labels import LabelWriter
from annotator.synth.writer import RecordingWriter, save_maps

BACKDROP_VERSION = 1
HELD_OUT_SHARE = 0.2
SEVEN_SCENES_FOCAL = 585.0
OVERLAP_EVERY, OVERLAP_GRID = 5, (80, 60)  # the sweep's view overlap on every 5th frame, depth at 80x60
RECORDINGS = ("reference", "query", "auxiliary")
DAVIS_SHARE = 0.25  # of the cut-outs; the rest from COCO photos
MIN_GAP = 20  # sweep frames between the reference and the query stretch
STATES = {"unchanged": {"reference", "query", "auxiliary"}, "appeared": {"query", "auxiliary"},
          "disappeared": {"reference", "auxiliary"}}


@dataclass
class Sweep:
    """A real RGB-D sweep: per frame a colour image, a depth map and its cam_from_world pose."""

    root: Path
    colour: list[Path]
    depth: list[Path]
    poses: np.ndarray  # (N, 4, 4) cam_from_world
    camera: PinholeCamera

    def __len__(self) -> int:
        return len(self.colour)

    def rgb(self, i: int, size: tuple[int, int]) -> np.ndarray:
        bgr = cv2.imread(str(self.colour[i]), cv2.IMREAD_COLOR)
        if bgr is None:
            raise InputError(f"{self.colour[i]}: missing or unreadable frame")
        return np.ascontiguousarray(cv2.resize(bgr, size, interpolation=cv2.INTER_AREA)[..., ::-1])

    def depth_m(self, i: int, size: tuple[int, int]) -> np.ndarray:
        mm = cv2.imread(str(self.depth[i]), cv2.IMREAD_UNCHANGED)
        if mm is None or mm.dtype != np.uint16:
            raise InputError(f"{self.depth[i]}: missing or not a 16-bit depth map")
        d = cv2.resize(mm, size, interpolation=cv2.INTER_NEAREST).astype(np.float32) / 1000.0
        d[(d < 0.2) | (d > 8.0)] = 0  # 7-Scenes marks invalid depth 65535
        return d


def read_sweep(root: Path) -> Sweep:
    """A 7-Scenes sweep folder, checked frame by frame (every colour frame needs its depth and pose)."""
    root = Path(root)
    colour = sorted(root.glob("frame-*.color.jpg")) or sorted(root.glob("frame-*.color.png"))
    if len(colour) < 20:
        raise InputError(f"{root}: {len(colour)} frame-NNNNNN.color.jpg frames; --backdrop takes a 7-Scenes sweep "
                         "(colour, depth and pose per frame, at least 20 frames), e.g. ../shared/data/real_train/"
                         "redkitchen")
    stems = [p.name.split(".")[0] for p in colour]
    depth = [root / f"{s}.depth.png" for s in stems]
    poses = []
    for s, d in zip(stems, depth):
        pose = root / f"{s}.pose.txt"
        if not d.is_file() or not pose.is_file():
            raise InputError(f"{root / s}: no {'depth map' if not d.is_file() else 'pose'}; every frame of a 7-Scenes "
                             "sweep needs .depth.png and .pose.txt")
        try:
            world_from_cam = np.loadtxt(pose).reshape(4, 4)
            poses.append(np.linalg.inv(world_from_cam))
        except (ValueError, np.linalg.LinAlgError):
            raise InputError(f"{pose}: not a 4x4 camera-to-world matrix") from None
    first = cv2.imread(str(colour[0]), cv2.IMREAD_COLOR)
    if first is None:
        raise InputError(f"{colour[0]}: unreadable image")
    h, w = first.shape[:2]
    intrinsics = root / "camera-intrinsics.txt"
    K = np.loadtxt(intrinsics).reshape(3, 3) if intrinsics.is_file() else None
    camera = (PinholeCamera(K[0, 0], K[1, 1], K[0, 2], K[1, 2], w, h) if K is not None else
              PinholeCamera(SEVEN_SCENES_FOCAL, SEVEN_SCENES_FOCAL, (w - 1) / 2, (h - 1) / 2, w, h))
    return Sweep(root, colour, depth, np.stack(poses), camera)


@functools.lru_cache(maxsize=4)
def sweep_overlap(root: str) -> tuple[np.ndarray, np.ndarray]:
    """(frame indices, overlap matrix) of every ``OVERLAP_EVERY``-th frame: the share of frame a's depth
    points that land inside frame b and agree with b's depth within 10 %."""
    sweep = read_sweep(Path(root))
    index = np.arange(0, len(sweep), OVERLAP_EVERY)
    camera = sweep.camera.scaled(*OVERLAP_GRID)
    depth = [sweep.depth_m(i, OVERLAP_GRID) for i in index]
    w, h = OVERLAP_GRID
    overlap = np.zeros((len(index), len(index)))
    for a, i in enumerate(index):
        pts = backproject_depth(camera, sweep.poses[i], depth[a]).reshape(-1, 3)
        pts = pts[np.isfinite(pts).all(1)]
        for b, j in enumerate(index):
            uv, z = project(camera, sweep.poses[j], pts)
            x, y = np.round(uv[:, 0]), np.round(uv[:, 1])
            ok = (z > 0.1) & (x >= 0) & (x < w) & (y >= 0) & (y < h)
            seen = depth[b][np.clip(y, 0, h - 1).astype(int), np.clip(x, 0, w - 1).astype(int)]
            overlap[a, b] = (ok & (np.abs(seen - z) < 0.1 * z)).sum() / max(len(pts), 1)
    return index, overlap


def split_windows(n: int, index: np.ndarray, overlap: np.ndarray) -> dict[str, tuple[int, int]]:
    """The held-out windows [start, end) of an n-frame sweep: ``query`` the last HELD_OUT_SHARE, ``reference``
    the window of that length, apart from it, whose frames see the query window's best."""
    m = int(round(HELD_OUT_SHARE * n))
    query = (n - m, n)
    rows = index >= query[0]
    best, best_score = None, -1.0
    for start in range(0, n - 2 * m - m // 4 + 1, OVERLAP_EVERY):
        cols = (index >= start) & (index < start + m)
        score = overlap[np.ix_(rows, cols)].max(1).mean()
        if score > best_score:
            best, best_score = start, score
    if best is None:
        raise InputError(f"a sweep of {n} frames is too short to hold out a query and a reference window")
    return {"query": query, "reference": (best, best + m)}


def _runs(allowed: np.ndarray) -> list[tuple[int, int]]:
    """The [start, end) runs of consecutive True."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], allowed.astype(int), [0]])))
    return list(zip(edges[::2], edges[1::2]))


@dataclass(frozen=True)
class Stretches:
    """The sweep's frames each recording takes."""

    reference: np.ndarray
    query: np.ndarray
    auxiliary: np.ndarray

    def of(self, rec: str) -> np.ndarray:
        return getattr(self, rec)


def view_angles(poses: np.ndarray) -> np.ndarray:
    """(N, N) degrees between the optical axes of N cam_from_world poses."""
    axes = poses[:, 2, :3]  # the camera's z axis in the world: the rotation's third row
    return np.degrees(np.arccos(np.clip(axes @ axes.T, -1, 1)))


def keep_viewpoints(candidates: list[tuple[float, float, int, int]], viewpoint: float) -> list:
    """The candidate stretch pairs (overlap, view angle, query start, reference start) a draw takes from.
    ``viewpoint`` 0: those that see at least 0.75 of the best overlap with the query's surfaces; 1: of those that
    see half of it, the fifth whose reference frames look at the query's surfaces from the most different
    directions (each query frame against the reference frame that sees most of it)."""
    best = max(c[0] for c in candidates)
    good = [c for c in candidates if c[0] >= (0.75 - 0.25 * viewpoint) * best]
    if viewpoint == 0:  # in the order drawn from before the setting existed, so those pairs stay the same
        return good
    widest = sorted(good, key=lambda c: -c[1])  # stable: the draw is the same for the same inputs
    return widest[:max(1, int(np.ceil((1 - 0.8 * viewpoint) * len(good))))]


def choose_stretches(rng: np.random.Generator, n: int, index: np.ndarray, overlap: np.ndarray, angles: np.ndarray,
                     split: str, frames: tuple[int, int], viewpoint: float = 0.0) -> Stretches:
    """A query stretch (2L consecutive frames: the query its even, the auxiliary its odd ones) and a
    reference stretch at another time that sees the query's surfaces (``keep_viewpoints``; ``overlap`` and
    ``angles``, the ``view_angles``, are of the ``index`` frames)."""
    windows = split_windows(n, index, overlap)
    if split == "test":
        query_pool = np.zeros(n, bool)
        query_pool[slice(*windows["query"])] = True
        ref_pool = np.zeros(n, bool)
        ref_pool[slice(*windows["reference"])] = True
    else:
        query_pool = np.ones(n, bool)
        for a, b in windows.values():
            query_pool[a:b] = False
        ref_pool = query_pool
    longest = max(b - a for a, b in _runs(query_pool))
    lq = int(rng.integers(frames[0], frames[1] + 1))
    lq = min(lq, longest // 2)
    lr = min(int(rng.integers(frames[0], frames[1] + 1)), max(b - a for a, b in _runs(ref_pool)) // 2)
    candidates = []
    for qa, qb in _runs(query_pool):
        for qs in range(qa, qb - 2 * lq + 1, 5):
            for ra, rb in _runs(ref_pool):
                for rs in range(ra, rb - 2 * lr + 1, 5):
                    if rs < qs + 2 * lq + MIN_GAP and qs < rs + 2 * lr + MIN_GAP:  # apart in time
                        continue
                    rows = np.flatnonzero((index >= qs) & (index < qs + 2 * lq))
                    cols = np.flatnonzero((index >= rs) & (index < rs + 2 * lr))
                    if len(rows) and len(cols):
                        seen = overlap[np.ix_(rows, cols)]
                        angle = angles[rows, cols[seen.argmax(1)]].mean()
                        candidates.append((seen.max(1).mean(), angle, qs, rs))
    if not candidates:
        raise InputError(f"no two stretches of {2 * lq} frames apart in time in this sweep's {split} part; "
                         "give fewer --frames or a longer sweep")
    good = keep_viewpoints(candidates, viewpoint)
    _, _, qs, rs = good[rng.integers(len(good))]
    parity = int(rng.integers(2))
    return Stretches(reference=np.arange(rs + parity, rs + 2 * lr, 2), query=np.arange(qs, qs + 2 * lq, 2),
                     auxiliary=np.arange(qs + 1, qs + 2 * lq, 2))


def up_direction(sweep: Sweep, frames: np.ndarray) -> np.ndarray:
    """The world's up: the dominant normal of the horizontal surfaces (table, floor) in the frames'
    depth, started from the cameras' mean up (a hand-held camera is held roughly upright)."""
    normals = np.concatenate([_normals(sweep, i)[1] for i in frames[:: max(1, len(frames) // 8)]])
    up = -sweep.poses[frames][:, 1, :3].mean(0)  # a camera's y axis (down) in world coordinates: row 1 of R
    up /= np.linalg.norm(up)
    for cos in (np.cos(np.radians(60)), np.cos(np.radians(25)), np.cos(np.radians(10))):
        near = normals[normals @ up > cos]
        if len(near) < 50:
            break
        up = near.mean(0)
        up /= np.linalg.norm(up)
    return up


def _normals(sweep: Sweep, i: int) -> tuple[np.ndarray, np.ndarray]:
    """World points and unit normals (facing the camera) on an 80x60 grid of frame i's depth."""
    camera = sweep.camera.scaled(*OVERLAP_GRID)
    pts = backproject_depth(camera, sweep.poses[i], sweep.depth_m(i, OVERLAP_GRID))
    n = np.cross(pts[1:, :-1] - pts[:-1, :-1], pts[:-1, 1:] - pts[:-1, :-1])
    n /= np.linalg.norm(n, axis=-1, keepdims=True) + 1e-12
    centre = -sweep.poses[i][:3, :3].T @ sweep.poses[i][:3, 3]
    facing = ((centre - pts[:-1, :-1]) * n).sum(-1, keepdims=True)
    n = np.where(facing < 0, -n, n)
    p, n = pts[:-1, :-1].reshape(-1, 3), n.reshape(-1, 3)
    ok = np.isfinite(n).all(1) & np.isfinite(p).all(1)
    return p[ok], n[ok]


@dataclass
class Cutout:
    """An object cut out of a real photo: RGB, alpha (0..1) and where it came from."""

    rgb: np.ndarray
    alpha: np.ndarray
    source: str

    @property
    def mean(self) -> np.ndarray:
        w = self.alpha[..., None]
        return (self.rgb * w).sum((0, 1)) / max(float(w.sum()), 1e-6)


def _cutout(rgb: np.ndarray, mask: np.ndarray, source: str) -> Cutout | None:
    """The masked object cropped, or None when it is small, thin or cut by the photo's border."""
    ys, xs = np.nonzero(mask)
    h, w = mask.shape
    if len(xs) < 40 * 40 or xs.min() < 3 or ys.min() < 3 or xs.max() > w - 4 or ys.max() > h - 4:
        return None
    x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    if not 0.3 <= (y1 - y0) / (x1 - x0) <= 4:
        return None
    alpha = cv2.erode(mask[y0:y1, x0:x1].astype(np.uint8), np.ones((3, 3), np.uint8)).astype(np.float32)
    return Cutout(np.ascontiguousarray(rgb[y0:y1, x0:x1]), cv2.GaussianBlur(alpha, (3, 3), 0.8), source)


@dataclass(frozen=True)
class CutoutSource:
    """One object to cut out, read only when chosen: a COCO polygon or a DAVIS frame's mask."""

    image: Path
    polygon: int | None = None  # COCO: the instance's line in the label file
    mask: Path | None = None    # DAVIS: the frame's mask

    def read(self, coco_root: Path) -> Cutout | None:
        rgb = real_photos.read_rgb(self.image)
        if self.mask is not None:
            return _cutout(rgb, real_photos.read_mask(self.mask), f"davis:{self.image.parent.name}/{self.image.name}")
        polygon = real_photos.coco_polygons(coco_root, self.image, rgb.shape[1::-1])[self.polygon]
        mask = cv2.fillPoly(np.zeros(rgb.shape[:2], np.uint8), [polygon], 1).astype(bool)
        return _cutout(rgb, mask, f"coco:{self.image.name}#{self.polygon}")


def cutout_sources(root: Path, split: str, davis_every: int = 15) -> tuple[list[CutoutSource], list[CutoutSource]]:
    """The COCO instances and DAVIS frames of ``split`` ("train" or "held-out") under a real_train folder."""
    coco, davis = Path(root) / "coco128_seg", Path(root) / "davis2016"
    if not coco.is_dir() and not davis.is_dir():
        raise InputError(f"{root}: no coco128_seg/ or davis2016/; --cutouts takes a folder of real photos with masks "
                         "(the layout of ../shared/data/real_train)")
    photos = []
    if coco.is_dir():
        for image in real_photos.coco_images(coco, split):
            lines = (coco / "labels" / "train2017" / f"{image.stem}.txt")
            count = len(lines.read_text().splitlines()) if lines.is_file() else 0
            photos += [CutoutSource(image, polygon=k) for k in range(count)]
    frames = []
    if davis.is_dir():
        for video in real_photos.davis_videos(davis, split):
            images, masks = real_photos.davis_video(davis, video)
            frames += [CutoutSource(f, mask=m) for f, m in list(zip(images, masks))[::davis_every]]
    return photos, frames


@dataclass
class PlacedObject:
    """A cut-out standing upright on a surface: base centre, right and up axes (world), size (metres)."""

    id: int
    cutout: Cutout
    base: np.ndarray
    right: np.ndarray
    up: np.ndarray
    width: float
    height: float
    change: str = "unchanged"
    states: set[str] = field(default_factory=set)
    twin: int | None = None

    def corners(self) -> np.ndarray:
        """World corners matching the cut-out's (0, 0), (w, 0), (w, h), (0, h) pixel corners."""
        half, top = self.right * self.width / 2, self.up * self.height
        return np.stack([self.base - half + top, self.base + half + top, self.base + half, self.base - half])

    def record(self) -> dict:
        c = self.corners()
        change = None if self.change == "unchanged" else self.change
        return {"id": self.id, "shape": "cutout", "source": self.cutout.source, "change": change,
                "relocation_of": self.twin, "in_reference": "reference" in self.states,
                "in_query": "query" in self.states, "box_min": c.min(0).round(5).tolist(),
                "box_max": c.max(0).round(5).tolist()}


def draw(obj: PlacedObject, camera: PinholeCamera, cam_from_world: np.ndarray, rgb: np.ndarray,
         scene_depth: np.ndarray, zbuf: np.ndarray, instance: np.ndarray) -> int:
    """Draw ``obj`` into the frame in place where nothing (the sensor depth, an object drawn before) is in
    front; returns the number of pixels it shows. ``zbuf`` and ``instance`` take its depth and id there."""
    uv, z = project(camera, cam_from_world, obj.corners())
    if (z < 0.15).any():
        return 0
    h, w = zbuf.shape
    x0, y0 = np.maximum(np.floor(uv.min(0)).astype(int), 0)
    x1, y1 = np.minimum(np.ceil(uv.max(0)).astype(int) + 1, (w, h))
    if x1 <= x0 or y1 <= y0:
        return 0
    cut = obj.cutout
    ch, cw = cut.alpha.shape
    scale = min(1.0, 1.5 * max(np.ptp(uv[:, 1]) / ch, np.ptp(uv[:, 0]) / cw))  # resample once, no aliasing
    src_rgb, src_alpha = cut.rgb, cut.alpha
    if scale < 1.0:
        size = (max(2, round(cw * scale)), max(2, round(ch * scale)))
        src_rgb = cv2.resize(cut.rgb, size, interpolation=cv2.INTER_AREA)
        src_alpha = cv2.resize(cut.alpha, size, interpolation=cv2.INTER_AREA)
    sh, sw = src_alpha.shape
    src = np.float32([[0, 0], [sw, 0], [sw, sh], [0, sh]]) - 0.5
    H = cv2.getPerspectiveTransform(src, (uv - (x0, y0)).astype(np.float32))
    box = (x1 - x0, y1 - y0)
    alpha = cv2.warpPerspective(src_alpha, H, box, flags=cv2.INTER_LINEAR, borderValue=0)
    colour = cv2.warpPerspective(src_rgb, H, box, flags=cv2.INTER_LINEAR, borderValue=0).astype(np.float32)
    # the cut-out's depth at each pixel: its plane n . X = d in camera coordinates, met by the pixel's ray
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    normal = R @ np.cross(obj.right, obj.up)
    d = normal @ (R @ obj.base + t)
    xs, ys = np.meshgrid(np.arange(x0, x1), np.arange(y0, y1))
    ray_dot = normal[0] * (xs - camera.cx) / camera.fx + normal[1] * (ys - camera.cy) / camera.fy + normal[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.where(np.abs(ray_dot) > 1e-6, d / ray_dot, np.inf)
    scene = scene_depth[y0:y1, x0:x1]
    front = (depth > 0) & ((scene <= 0) | (scene > depth - (0.03 + 0.03 * depth))) & (depth < zbuf[y0:y1, x0:x1])
    alpha = alpha * front
    shown = alpha >= 0.5
    if not shown.any():
        return 0
    region = rgb[y0:y1, x0:x1]
    gain = np.clip((region[shown].reshape(-1, 3).mean(0) + 1) / (cut.mean + 1), 0.1, 10) ** 0.3
    a = alpha[..., None]
    region[:] = np.clip(a * colour * np.clip(gain, 0.6, 1.6) + (1 - a) * region, 0, 255).astype(np.uint8)
    zbuf[y0:y1, x0:x1][shown] = depth[shown]
    instance[y0:y1, x0:x1][shown] = obj.id
    return int(shown.sum())


def render(objects: list[PlacedObject], camera: PinholeCamera, cam_from_world: np.ndarray, rgb: np.ndarray,
           scene_depth: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The frame with ``objects`` drawn (farthest first, so soft edges blend over what is behind), its depth
    (the sensor's, the objects' where they show) and instance ids (objects 1-255, the backdrop 1000)."""
    rgb = rgb.copy()
    zbuf = np.full(scene_depth.shape, np.inf, np.float32)
    instance = np.full(scene_depth.shape, 1000, np.uint16)
    centre = -cam_from_world[:3, :3].T @ cam_from_world[:3, 3]
    for obj in sorted(objects, key=lambda o: -np.linalg.norm(o.base - centre)):
        draw(obj, camera, cam_from_world, rgb, scene_depth, zbuf, instance)
    depth = np.where(np.isfinite(zbuf), zbuf, scene_depth)
    return rgb, depth, instance


def _relight(rgb: np.ndarray, gain: np.ndarray, gamma: float) -> np.ndarray:
    return np.clip(255 * (rgb / 255.0) ** gamma * gain, 0, 255).astype(np.uint8)


@dataclass
class DirectionalLight:
    """A light the sweep did not have (``relight``): from a world direction, of a strength in [0, 1]."""

    direction: np.ndarray  # unit, world frame, towards the light
    strength: float

    @classmethod
    def draw(cls, rng: np.random.Generator, up: np.ndarray, strength: float) -> "DirectionalLight":
        """From above the horizon (0.2..1 of the way up), any azimuth; ``strength`` x 0.5..1."""
        side = rng.normal(size=3)
        side -= (side @ up) * up
        side /= np.linalg.norm(side) + 1e-12
        elevation = float(rng.uniform(0.2, 1.0))
        direction = elevation * up + np.sqrt(1 - elevation ** 2) * side
        return cls(direction / np.linalg.norm(direction), float(strength * rng.uniform(0.5, 1.0)))

    def shading(self, camera: PinholeCamera, cam_from_world: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """The gain (H, W) the light puts on a frame: (1 - s) + 2 s max(0, n . l) with n the normals of the
        depth (surfaces facing the light brighten, those turned away darken, the mean stays near 1),
        smoothed over the sensor's noise; pixels without depth get the frame's mean gain."""
        valid = (depth > 0).astype(np.float32)  # the depth smoothed over its holes, not into them
        smooth = cv2.GaussianBlur(depth, (0, 0), 3.0) / np.maximum(cv2.GaussianBlur(valid, (0, 0), 3.0), 1e-3)
        pts = backproject_depth(camera, cam_from_world, smooth * valid)
        n = np.cross(np.gradient(pts, axis=1), np.gradient(pts, axis=0))
        n /= np.linalg.norm(n, axis=-1, keepdims=True) + 1e-12
        centre = -cam_from_world[:3, :3].T @ cam_from_world[:3, 3]
        n *= np.sign(((centre - pts) * n).sum(-1, keepdims=True))  # facing the camera
        gain = (1 - self.strength) + 2 * self.strength * np.clip(n @ self.direction, 0, 1)
        ok = np.isfinite(gain)
        gain = np.where(ok, gain, gain[ok].mean() if ok.any() else 1.0).astype(np.float32)
        return cv2.GaussianBlur(gain, (0, 0), 2.0)


@dataclass
class Placer:
    """Finds spots for cut-outs: horizontal surface points of the query stretch's depth where an object of
    the drawn size stands free (some view shows >= 90 % of it) and is seen well by the query (>= 30 % of its
    sampled frames) and the reference (>= 20 %), apart from the objects placed before."""

    sweep: Sweep
    stretches: Stretches
    up: np.ndarray
    candidates: np.ndarray  # (M, 3) surface points
    camera: PinholeCamera   # the coarse camera the checks run at
    depth: dict[int, np.ndarray]
    placed: list[PlacedObject] = field(default_factory=list)

    @classmethod
    def build(cls, sweep: Sweep, stretches: Stretches, up: np.ndarray) -> "Placer":
        points = []
        for i in stretches.query[:: max(1, len(stretches.query) // 6)]:
            p, n = _normals(sweep, i)
            z = (sweep.poses[i][:3, :3] @ p.T).T[:, 2] + sweep.poses[i][2, 3]
            points.append(p[(n @ up > np.cos(np.radians(12))) & (z > 0.4) & (z < 3.5)])
        frames = {i for rec in ("reference", "query") for i in stretches.of(rec)[::3]}
        size = (160, 120)
        return cls(sweep, stretches, up, np.concatenate(points), sweep.camera.scaled(*size),
                   {i: sweep.depth_m(i, size) for i in frames})

    def seen(self, obj: PlacedObject, rec: str) -> tuple[float, float]:
        """(share of the recording's sampled frames that show >= 0.4 % of the frame of it, the largest
        unoccluded share of its outline in any of them)."""
        hits, free = 0, 0.0
        frames = self.stretches.of(rec)[::3]
        for i in frames:
            depth = self.depth[i]
            zbuf = np.full(depth.shape, np.inf, np.float32)
            inst = np.zeros(depth.shape, np.uint16)
            canvas = np.zeros((*depth.shape, 3), np.uint8)
            shown = draw(obj, self.camera, self.sweep.poses[i], canvas, depth, zbuf, inst)
            whole = draw(obj, self.camera, self.sweep.poses[i], canvas, np.zeros_like(depth),
                         np.full(depth.shape, np.inf, np.float32), inst)
            if whole:
                free = max(free, shown / whole)
                hits += shown >= 0.004 * depth.size and whole <= 0.25 * depth.size
        return hits / len(frames), free

    def place(self, rng: np.random.Generator, obj_id: int, cutout: Cutout, height: float, states: set[str],
              attempts: int = 60) -> PlacedObject | None:
        aspect = cutout.alpha.shape[1] / cutout.alpha.shape[0]
        height = min(height, 0.5 / aspect)
        width = height * aspect
        centre = np.mean([-self.sweep.poses[i][:3, :3].T @ self.sweep.poses[i][:3, 3]
                          for i in self.stretches.query], 0)
        for _ in range(attempts):
            base = self.candidates[rng.integers(len(self.candidates))]
            if any(np.linalg.norm(base - o.base) < (width + o.width) / 2 + 0.03 for o in self.placed):
                continue
            view = base - centre
            right = np.cross(view, self.up)  # facing the query's cameras, standing along up
            if np.linalg.norm(right) < 1e-6:
                continue
            right /= np.linalg.norm(right)
            obj = PlacedObject(obj_id, cutout, base, right, self.up, width, height, states=states)
            q, free_q = self.seen(obj, "query")
            r, free_r = self.seen(obj, "reference")
            if q >= 0.3 and r >= 0.2 and max(free_q, free_r) >= 0.9:
                self.placed.append(obj)
                return obj
        return None


def _kinds(rng: np.random.Generator, changes: int) -> list[str]:
    """Change units adding up to ``changes`` (a move counts 2, as the generator's relocations)."""
    kinds = []
    while len(kinds) < changes:
        k = rng.choice(["appeared", "disappeared", "moved"], p=[0.4, 0.4, 0.2])
        kinds += ["moved"] if k == "moved" and changes - len(kinds) >= 2 else [str(k if k != "moved" else "appeared")]
    return kinds


def generate_pair(conf: dict, seed_sequence: np.random.SeedSequence, out: Path, progress: bool,
                  source: str) -> dict:
    """One pair on the backdrop into ``out`` (the generator's pair layout); returns its meta record."""
    spec = conf["backdrop"]
    rng = np.random.default_rng(seed_sequence)
    sweep = read_sweep(Path(spec["sweep"]))
    index, overlap = sweep_overlap(str(sweep.root))
    stretches = choose_stretches(rng, len(sweep), index, overlap, view_angles(sweep.poses[index]), spec["split"],
                                 tuple(conf["frames"]), conf["viewpoint"])
    up = up_direction(sweep, stretches.query)
    placer = Placer.build(sweep, stretches, up)
    photos, frames = cutout_sources(Path(spec["cutouts"]), "held-out" if spec["split"] == "test" else "train")
    coco_root = Path(spec["cutouts"]) / "coco128_seg"

    def cutout() -> Cutout:
        first, other = (frames, photos) if rng.random() < DAVIS_SHARE else (photos, frames)
        for pool in (first, other):
            for _ in range(100 if pool else 0):  # most COCO instances are small or cut by the border: drawn again
                if (c := pool[rng.integers(len(pool))].read(coco_root)) is not None:
                    return c
        raise InputError(f"{spec['cutouts']}: no object of >= 40x40 px clear of its photo's border among 200 drawn; "
                         "give --cutouts a folder of photos with larger objects")

    heights = conf["heights_m"]
    objects: list[PlacedObject] = []
    changes = int(rng.integers(conf["changes"][0], conf["changes"][1] + 1))
    drawn = int(rng.integers(conf["objects"][0], conf["objects"][1] + 1))
    total = max(drawn, changes + 1) if changes else drawn  # a changed pair keeps an unchanged object or more
    for kind in _kinds(rng, changes) + ["unchanged"] * (total - changes):
        c, h = cutout(), float(rng.uniform(*heights))
        if kind == "moved":
            a = placer.place(rng, len(objects) + 1, c, h, STATES["disappeared"])
            b = a and placer.place(rng, len(objects) + 2, c, h, STATES["appeared"])
            if a is None or b is None:
                if a is not None:
                    placer.placed.remove(a)
                continue
            a.change, b.change, a.twin, b.twin = "disappeared", "appeared", b.id, a.id
            objects += [a, b]
        elif (o := placer.place(rng, len(objects) + 1, c, h, STATES[kind])) is not None:
            o.change = kind
            objects.append(o)
    size = tuple(conf["size"])
    camera = sweep.camera.scaled(*size)
    gt = out / "gt"
    for rec in (*RECORDINGS, "query_auxiliary_state"):
        (gt / "depth" / rec).mkdir(parents=True)
        (gt / "instance" / rec).mkdir(parents=True)
    changed = {o.id: o.change for o in objects if o.change != "unchanged"}
    labels = LabelWriter(gt, size, {i: {"kind": k, "label": f"object {i}"} for i, k in changed.items()}, source)
    changed_lut = np.zeros(65536, np.uint16)
    changed_lut[list(changed)] = list(changed)
    lights = {"reference": (np.ones(3), 1.0)}
    for rec, share in (("query", 1.0), ("auxiliary", 0.3)):
        amount = conf["lighting_change"] * share
        lights[rec] = (1 + amount * rng.uniform(-0.3, 0.3, 3), float(np.exp(amount * rng.uniform(-0.3, 0.3))))
    noise_rng = np.random.default_rng(seed_sequence.spawn(1)[0])
    new_light = {}  # drawn after every other draw: a pair without relight is the pair it was
    if conf.get("relight", 0.0) > 0:
        light = DirectionalLight.draw(rng, up, conf["relight"])
        new_light = {"query": light, "auxiliary": DirectionalLight(light.direction, 0.3 * light.strength)}
    recordings = {}
    for rec in RECORDINGS:
        shown = [o for o in objects if rec in o.states]
        writer = RecordingWriter(out, rec, conf["format"], conf["fps"], size)
        for k, i in enumerate(tqdm(stretches.of(rec), desc=f"{out.name} {rec}", leave=False, disable=not progress)):
            backdrop, depth = sweep.rgb(i, size), sweep.depth_m(i, size)
            rgb, d, inst = render(shown, camera, sweep.poses[i], backdrop, depth)
            noise = noise_rng.normal(0, conf["noise_std"], rgb.shape) * (inst < 1000)[..., None]  # the drawn objects'
            noisy = np.clip(rgb.astype(np.float32) + noise, 0, 255)
            if rec in new_light:
                noisy *= new_light[rec].shading(camera, sweep.poses[i], d)[..., None]
            rgb = _relight(np.clip(noisy, 0, 255), *lights[rec])
            if conf["jpeg_quality"]:
                ok, buf = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(conf["jpeg_quality"])])
                rgb = np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
            writer.write(rgb)
            save_maps(gt, rec, k, d, inst)
            if rec == "query":  # the auxiliary state seen along the query path: the labels' source
                _, d_all, inst_all = render(objects, camera, sweep.poses[i], backdrop, depth)
                save_maps(gt, "query_auxiliary_state", k, d_all, inst_all)
                labels.add(k, changed_lut[inst_all].astype(np.int32))
        writer.close()
        recordings[rec] = {"path": writer.path.name, "frames": len(stretches.of(rec)), "fps": conf["fps"],
                           "lighting": {"gain": lights[rec][0].round(4).tolist(), "gamma": round(lights[rec][1], 4),
                                        **({"light_direction": new_light[rec].direction.round(4).tolist(),
                                            "light_strength": round(new_light[rec].strength, 4)}
                                           if rec in new_light else {})},
                           "sweep_frames": stretches.of(rec).tolist()}
    labels.close()
    write_json(gt / "cameras.json", {"camera": camera.to_dict(),
                                     "convention": "cam_from_world, OpenCV axes, the sweep's world frame",
                                     "up": up.round(6).tolist(),
                                     **{rec: sweep.poses[stretches.of(rec)].round(8).tolist() for rec in RECORDINGS}})
    kinds = list(changed.values())
    return {"size": list(size), "camera": camera.to_dict(), "recordings": recordings,
            "backdrop": {"sweep": str(sweep.root), "split": spec["split"], "up": up.round(6).tolist()},
            "changes": {"requested": changes, "total": len(changed), "appeared": kinds.count("appeared"),
                        "disappeared": kinds.count("disappeared"),
                        "relocations": sum(1 for o in objects if o.twin is not None) // 2},
            "objects": [o.record() for o in objects]}
