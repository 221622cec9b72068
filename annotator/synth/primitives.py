"""Convex solids made of textured planar faces: the only geometry the renderer knows.

Every object, furniture piece and the room itself is a convex polyhedron. A face carries its
own texture frame (origin, u and v axes in metres, texels per metre) so that texturing is exact
in the face's plane, and an instance id for the ground-truth maps.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Face:
    """A convex planar polygon; ``vertices`` wind counter-clockwise seen from the ``normal`` side."""

    vertices: np.ndarray  # (n, 3) world
    normal: np.ndarray  # (3,) unit, the visible side
    origin: np.ndarray  # texture frame origin (3,)
    axis_u: np.ndarray  # (3,) unit, in the plane
    axis_v: np.ndarray  # (3,) unit, in the plane; seen from the normal side u is right, v down
    texture: int
    texels_per_m: tuple[float, float]
    tint: np.ndarray = field(default_factory=lambda: np.ones(3))

    def polygon_2d(self) -> np.ndarray:
        """Vertices in the face's (u, v) frame, counter-clockwise."""
        d = self.vertices - self.origin
        return np.stack([d @ self.axis_u, d @ self.axis_v], 1)


@dataclass
class Solid:
    """A convex polyhedron (or, with ``inside_out``, the room seen from within)."""

    instance: int
    faces: list[Face]
    inside_out: bool = False

    @property
    def vertices(self) -> np.ndarray:
        return np.concatenate([f.vertices for f in self.faces])

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        v = self.vertices
        c = 0.5 * (v.min(0) + v.max(0))
        return c, float(np.linalg.norm(v - c, axis=1).max())

    def half_spaces(self) -> tuple[np.ndarray, np.ndarray]:
        """(normals (F, 3), offsets (F,)) with the solid = {x : normals @ x <= offsets}."""
        n = np.stack([f.normal for f in self.faces])
        c = np.array([f.normal @ f.vertices[0] for f in self.faces])
        return (-n, -c) if self.inside_out else (n, c)


def _face(vertices: np.ndarray, normal: np.ndarray, texture: int, texels_per_m, tint,
          fit_texture: tuple[int, int] | None = None) -> Face:
    """Build a face with an upright texture frame (v points down on vertical faces)."""
    normal = normal / np.linalg.norm(normal)
    down = np.array([0.0, 0.0, -1.0])
    if abs(normal @ down) > 0.9:  # horizontal face: v along world -y (or +y from below)
        down = np.array([0.0, -1.0, 0.0]) if normal[2] > 0 else np.array([0.0, 1.0, 0.0])
    axis_v = down - (down @ normal) * normal
    axis_v /= np.linalg.norm(axis_v)
    axis_u = np.cross(normal, axis_v)  # u right, v down for a viewer facing the normal
    d = vertices - vertices.mean(0)
    u, v = d @ axis_u, d @ axis_v
    origin = vertices.mean(0) + u.min() * axis_u + v.min() * axis_v
    if fit_texture is not None:  # one copy of the image fills the face exactly (labels, posters)
        texels_per_m = (fit_texture[0] / max(np.ptp(u), 1e-9), fit_texture[1] / max(np.ptp(v), 1e-9))
    return Face(vertices, normal, origin, axis_u, axis_v, texture, tuple(texels_per_m),
                np.asarray(tint, float))


def box(instance: int, centre, size, yaw: float, textures, texels_per_m=(400, 400), tint=(1, 1, 1),
        fit: dict[int, tuple[int, int]] | None = None) -> Solid:
    """An oriented box. ``textures`` is one id or six (+x, -x, +y, -y, +z, -z in the box frame);
    ``fit`` maps a face index to a texture size that should fill that face once."""
    centre, size = np.asarray(centre, float), np.asarray(size, float)
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    half = size / 2
    tex = [textures] * 6 if np.isscalar(textures) else list(textures)
    faces = []
    for k, (axis, sign) in enumerate([(0, 1), (0, -1), (1, 1), (1, -1), (2, 1), (2, -1)]):
        n_local = np.zeros(3)
        n_local[axis] = sign
        a, b = [i for i in range(3) if i != axis]
        # corners of the face in the box frame, counter-clockwise about n_local
        ea, eb = np.zeros(3), np.zeros(3)
        ea[a], eb[b] = half[a], half[b]
        if np.cross(ea, eb) @ n_local < 0:
            ea, eb = eb, ea
        base = n_local * half[axis]
        quad = np.stack([base - ea - eb, base + ea - eb, base + ea + eb, base - ea + eb])
        verts = quad @ R.T + centre
        faces.append(_face(verts, R @ n_local, tex[k], texels_per_m, tint,
                           (fit or {}).get(k)))
    return Solid(instance, faces)


def prism(instance: int, bottom_centre, radius: float, height: float, sides: int, yaw: float,
          side_texture: int, cap_texture: int, texels_per_m=(400, 400), tint=(1, 1, 1),
          wrap_texture: tuple[int, int] | None = None) -> Solid:
    """A regular ``sides``-gon prism standing on the xy plane (a cylinder when sides is large).
    With ``wrap_texture`` one copy of the image wraps once around the side."""
    p = np.asarray(bottom_centre, float)
    ang = yaw + 2 * np.pi * np.arange(sides) / sides
    ring = np.stack([radius * np.cos(ang), radius * np.sin(ang), np.zeros(sides)], 1) + p
    top = ring + [0, 0, height]
    faces = []
    side_len = 2 * radius * np.sin(np.pi / sides)
    for i in range(sides):
        j = (i + 1) % sides
        verts = np.stack([ring[i], ring[j], top[j], top[i]])
        mid = 0.5 * (ring[i] + ring[j]) - p
        n = np.array([mid[0], mid[1], 0.0])
        tpm = texels_per_m
        face = _face(verts, n, side_texture, tpm, tint)
        if wrap_texture is not None:  # continue the label around the prism
            tpm = (wrap_texture[0] / (sides * side_len), wrap_texture[1] / height)
            face.texels_per_m = tpm
            face.origin = face.origin - i * side_len * face.axis_u
        faces.append(face)
    faces.append(_face(top, np.array([0, 0, 1.0]), cap_texture, texels_per_m, tint))
    faces.append(_face(ring[::-1], np.array([0, 0, -1.0]), cap_texture, texels_per_m, tint))
    return Solid(instance, faces)


def room(instance_base: int, size, textures: dict[str, int], texels_per_m: float = 120) -> list[Solid]:
    """Floor, ceiling and four walls of an axis-aligned room [0, X] × [0, Y] × [0, Z], faces
    pointing inwards; each is its own solid (instance ids ``instance_base + k``)."""
    X, Y, Z = size
    corners = {
        "floor": ([[0, 0, 0], [X, 0, 0], [X, Y, 0], [0, Y, 0]], [0, 0, 1]),
        "ceiling": ([[0, 0, Z], [0, Y, Z], [X, Y, Z], [X, 0, Z]], [0, 0, -1]),
        "wall_south": ([[0, 0, 0], [0, 0, Z], [X, 0, Z], [X, 0, 0]], [0, 1, 0]),
        "wall_north": ([[0, Y, 0], [X, Y, 0], [X, Y, Z], [0, Y, Z]], [0, -1, 0]),
        "wall_west": ([[0, 0, 0], [0, Y, 0], [0, Y, Z], [0, 0, Z]], [1, 0, 0]),
        "wall_east": ([[X, 0, 0], [X, 0, Z], [X, Y, Z], [X, Y, 0]], [-1, 0, 0]),
    }
    solids = []
    for k, (name, (verts, n)) in enumerate(corners.items()):
        tex = textures["floor" if name == "floor" else "ceiling" if name == "ceiling" else "wall"]
        face = _face(np.array(verts, float), np.array(n, float), tex, (texels_per_m, texels_per_m), (1, 1, 1))
        solids.append(Solid(instance_base + k, [face], inside_out=True))
    return solids
