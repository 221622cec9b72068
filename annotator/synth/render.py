"""Exact z-buffered renderer of textured planar convex polygons.

For every face the pixels inside its (near-plane-clipped) screen bounds are intersected exactly
with the face's plane; the intersection gives the true depth (z-buffer) and the exact in-plane
texture coordinates (so texturing is perspective-correct by construction), and an inside test in
the face's own 2-D frame decides coverage. Pixel centres follow OpenCV (see ``geometry``).

``rasterize`` fills a geometry buffer (depth, instance, face, texture coordinates); ``shade``
turns it into colour under a ``Lighting``. Rasterizing extra solids into an existing buffer is how
the ground-truth pass composites the auxiliary state's extra objects into the query's view.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from annotator.geometry import PinholeCamera
from annotator.synth.primitives import Face, Solid
from annotator.synth.textures import TextureBank

NEAR = 0.05
_EDGE_EPS = 1e-9  # metres: closes cracks between faces that share an edge


@dataclass
class Lighting:
    """Lambertian lighting of one recording: ambient + a directional 'sun' + a point lamp,
    then a global exposure and colour-temperature gain (white balance)."""

    ambient: float = 0.45
    sun_direction: tuple[float, float, float] = (0.3, 0.2, -1.0)  # direction the light travels
    sun: float = 0.35
    lamp_position: tuple[float, float, float] = (2.0, 2.0, 2.5)
    lamp: float = 0.5
    lamp_range: float = 3.0
    exposure: float = 1.0
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


class SceneGeometry:
    """Faces of a set of solids flattened for rendering."""

    def __init__(self, solids: list[Solid]):
        self.solids = solids
        self.faces: list[Face] = [f for s in solids for f in s.faces]
        self.face_instance = np.array([s.instance for s in solids for _ in s.faces], np.int32)
        self.face_solid = np.array([i for i, s in enumerate(solids) for _ in s.faces], np.int32)
        self.normals = np.stack([f.normal for f in self.faces]) if self.faces else np.zeros((0, 3))
        self.offsets = np.array([f.normal @ f.vertices[0] for f in self.faces])
        self.closed = np.array([not s.inside_out for s in solids for _ in s.faces])
        self.texture = np.array([f.texture for f in self.faces], np.int64)
        self.texels_per_m = np.array([f.texels_per_m for f in self.faces], float)
        self.tint = (np.stack([f.tint for f in self.faces]).astype(np.float32) if self.faces
                     else np.zeros((0, 3), np.float32))
        # inside tests in each face's (u, v) frame: a·p <= b for every edge
        self.edges = []
        for f in self.faces:
            p = f.polygon_2d()
            area = np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1])
            q = np.roll(p, -1, 0)
            e = q - p
            a = np.stack([e[:, 1], -e[:, 0]], 1) * (1 if area > 0 else -1)  # outward edge normals
            a /= np.linalg.norm(a, axis=1, keepdims=True)
            b = np.sum(a * p, 1)
            self.edges.append((a, b + _EDGE_EPS))
        spheres = [s.bounding_sphere() for s in solids]
        self.sphere_centre = np.stack([c for c, _ in spheres]) if spheres else np.zeros((0, 3))
        self.sphere_radius = np.array([r for _, r in spheres])


@dataclass
class GBuffer:
    depth: np.ndarray  # (H, W) float64, inf where empty
    face: np.ndarray  # (H, W) int32 index into the geometry that drew it, -1 empty
    instance: np.ndarray  # (H, W) int32, 0 empty
    u: np.ndarray  # (H, W) in-plane texture coordinates (metres)
    v: np.ndarray
    owner: np.ndarray  # (H, W) index into ``geometries`` of what drew the pixel
    geometries: list  # the SceneGeometry objects rasterized into this buffer, in order

    @classmethod
    def empty(cls, camera: PinholeCamera) -> "GBuffer":
        shape = (camera.height, camera.width)
        return cls(np.full(shape, np.inf), np.full(shape, -1, np.int32), np.zeros(shape, np.int32),
                   np.zeros(shape), np.zeros(shape), np.zeros(shape, np.int16), [])


@functools.lru_cache(maxsize=8)
def _rays(camera: PinholeCamera) -> np.ndarray:
    return camera.pixel_rays()


def _clip_near(poly: np.ndarray, near: float) -> np.ndarray:
    """Sutherland–Hodgman clip of a camera-frame polygon against z >= near."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ina, inb = a[2] >= near, b[2] >= near
        if ina:
            out.append(a)
        if ina != inb:
            s = (near - a[2]) / (b[2] - a[2])
            out.append(a + s * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


def rasterize(camera: PinholeCamera, cam_from_world: np.ndarray, geometry: SceneGeometry,
              into: GBuffer | None = None) -> GBuffer:
    """Z-buffer every face of ``geometry`` into ``into`` (a new buffer when None)."""
    buf = GBuffer.empty(camera) if into is None else into
    if not geometry.faces:  # e.g. no object only in the auxiliary state (a pair without changes)
        return buf
    geo_index = len(buf.geometries)
    buf.geometries.append(geometry)
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    rays = _rays(camera)
    H, W = camera.height, camera.width
    # cull whole solids outside the view frustum (bounding spheres)
    sc = geometry.sphere_centre @ R.T + t
    r = geometry.sphere_radius
    hx, hy = max(camera.cx, W - 1 - camera.cx) / camera.fx, max(camera.cy, H - 1 - camera.cy) / camera.fy
    nx, ny = 1 / np.sqrt(1 + hx * hx), 1 / np.sqrt(1 + hy * hy)
    visible = (sc[:, 2] > NEAR - r) & (np.abs(sc[:, 0]) * nx - sc[:, 2] * hx * nx < r) \
        & (np.abs(sc[:, 1]) * ny - sc[:, 2] * hy * ny < r)
    n_cam = geometry.normals @ R.T
    c_cam = geometry.offsets + n_cam @ t  # plane n·X = c in camera coordinates
    front = c_cam < 0  # camera on the normal side
    draw = visible[geometry.face_solid] & (front | ~geometry.closed)
    for k in np.flatnonzero(draw):
        face = geometry.faces[k]
        poly = _clip_near(face.vertices @ R.T + t, NEAR)
        if len(poly) < 3:
            continue
        x = camera.fx * poly[:, 0] / poly[:, 2] + camera.cx
        y = camera.fy * poly[:, 1] / poly[:, 2] + camera.cy
        x0, x1 = max(int(np.ceil(x.min() - 1e-6)), 0), min(int(np.floor(x.max() + 1e-6)), W - 1)
        y0, y1 = max(int(np.ceil(y.min() - 1e-6)), 0), min(int(np.floor(y.max() + 1e-6)), H - 1)
        if x0 > x1 or y0 > y1:
            continue
        sub = rays[y0:y1 + 1, x0:x1 + 1]
        u_cam, v_cam = R @ face.axis_u, R @ face.axis_v
        o_cam = R @ face.origin + t
        proj = sub @ np.stack([n_cam[k], u_cam, v_cam], 1)  # (h, w, 3)
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = c_cam[k] / proj[..., 0]
        uu = depth * proj[..., 1] - o_cam @ u_cam
        vv = depth * proj[..., 2] - o_cam @ v_cam
        zsub = buf.depth[y0:y1 + 1, x0:x1 + 1]
        ok = (depth > NEAR) & (depth < zsub)
        a, b = geometry.edges[k]
        for (au, av), bb in zip(a, b):
            ok &= au * uu + av * vv <= bb
        if not ok.any():
            continue
        zsub[ok] = depth[ok]
        buf.face[y0:y1 + 1, x0:x1 + 1][ok] = k
        buf.instance[y0:y1 + 1, x0:x1 + 1][ok] = geometry.face_instance[k]
        buf.u[y0:y1 + 1, x0:x1 + 1][ok] = uu[ok]
        buf.v[y0:y1 + 1, x0:x1 + 1][ok] = vv[ok]
        buf.owner[y0:y1 + 1, x0:x1 + 1][ok] = geo_index
    return buf


def _sample_bilinear_wrap(textures: TextureBank, tex_id: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear, wrapping texture lookup of many textures at once (texel centres at +0.5)."""
    flat, start, width, height = textures.atlas()
    w, h, base = width[tex_id], height[tex_id], start[tex_id]
    x, y = x - 0.5, y - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0).astype(np.float32)[:, None], (y - y0).astype(np.float32)[:, None]
    x0 = x0.astype(np.int64) % w
    y0 = y0.astype(np.int64) % h
    x1, y1 = (x0 + 1) % w, (y0 + 1) % h
    r0, r1 = base + y0 * w, base + y1 * w
    return ((flat[r0 + x0] * (1 - fx) + flat[r0 + x1] * fx) * (1 - fy)
            + (flat[r1 + x0] * (1 - fx) + flat[r1 + x1] * fx) * fy)


def shade(buf: GBuffer, camera: PinholeCamera, cam_from_world: np.ndarray, textures: TextureBank,
          lighting: Lighting) -> np.ndarray:
    """Colour (H, W, 3) float32 in [0, 1] of a rasterized view."""
    H, W = buf.depth.shape
    rgb = np.zeros((H * W, 3), np.float32)
    hit = np.flatnonzero(buf.face.ravel() >= 0)
    if hit.size == 0:
        return rgb.reshape(H, W, 3)
    owner = buf.owner.ravel()[hit]
    face_idx = buf.face.ravel()[hit]
    # per-pixel face attributes, gathered from whichever geometry drew the pixel
    normal = np.empty((hit.size, 3))
    tex_id = np.empty(hit.size, np.int64)
    tpm = np.empty((hit.size, 2))
    tint = np.empty((hit.size, 3))
    for g, geo in enumerate(buf.geometries):
        sel = owner == g
        if not sel.any():
            continue
        fi = face_idx[sel]
        normal[sel] = geo.normals[fi]
        tex_id[sel] = geo.texture[fi]
        tpm[sel] = geo.texels_per_m[fi]
        tint[sel] = geo.tint[fi]
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    p_cam = _rays(camera).reshape(-1, 3)[hit] * buf.depth.ravel()[hit, None]
    p_world = (p_cam - t) @ R
    sun_dir = -np.asarray(lighting.sun_direction, float)
    sun_dir /= np.linalg.norm(sun_dir)
    to_lamp = np.asarray(lighting.lamp_position) - p_world
    dist = np.linalg.norm(to_lamp, axis=1)
    lamp = np.maximum(np.sum(normal * to_lamp, 1) / np.maximum(dist, 1e-9), 0) / (1 + (dist / lighting.lamp_range) ** 2)
    irradiance = lighting.ambient + lighting.sun * np.maximum(normal @ sun_dir, 0) + lighting.lamp * lamp
    albedo = _sample_bilinear_wrap(textures, tex_id, buf.u.ravel()[hit] * tpm[:, 0], buf.v.ravel()[hit] * tpm[:, 1])
    gain = lighting.exposure * np.asarray(lighting.white_balance, np.float32)
    rgb[hit] = albedo * tint * irradiance[:, None] * gain
    return np.clip(rgb, 0, 1).reshape(H, W, 3)
