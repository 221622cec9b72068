"""Procedural rooms: walls, furniture along the walls, small objects on the furniture, and the
reference / query / auxiliary states of one pair.

Objects appear (query only), disappear (reference only) or relocate (a disappearance at one
place plus an appearance of an identical copy elsewhere, with distinct ids). The auxiliary
state holds every object of both states at once, so all objects are placed together without
collisions.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from annotator.synth import textures as tx
from annotator.synth.primitives import Solid, box, prism, room

ROOM_ID, FURNITURE_ID, POSTER_ID = 1000, 1100, 1300
MAX_FURNITURE_HEIGHT = 1.3  # cameras fly above this, so they never enter furniture
APPEARED, DISAPPEARED = "appeared", "disappeared"


@dataclass
class Surface:
    """A rectangle objects can stand on: centre, half extents along its own axes, yaw, height."""

    centre: np.ndarray
    half: np.ndarray
    yaw: float
    z: float
    clearance: float

    def to_world(self, local_xy: np.ndarray) -> np.ndarray:
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return self.centre + np.array([[c, -s], [s, c]]) @ local_xy


@dataclass
class SceneObject:
    """One small object occupancy (the object table's row)."""

    id: int
    shape: str  # box | prism | flat
    solid: Solid
    states: set[str]  # which of {"reference", "query"} hold it (the auxiliary holds all)
    change: str | None = None  # appeared | disappeared | None
    twin: int | None = None  # the other id of a relocation

    def record(self) -> dict:
        v = self.solid.vertices
        return {"id": self.id, "shape": self.shape, "change": self.change, "relocation_of": self.twin,
                "in_reference": "reference" in self.states, "in_query": "query" in self.states,
                "box_min": v.min(0).round(5).tolist(), "box_max": v.max(0).round(5).tolist()}


@dataclass
class Room:
    size: np.ndarray
    textures: tx.TextureBank
    structure: list[Solid]  # room, furniture, posters: identical in every state
    surfaces: list[Surface]  # where objects can stand
    objects: list[SceneObject] = field(default_factory=list)
    changes_requested: int = 0  # drawn by populate; fewer are placed only when no seen spot is free

    def solids(self, state: str) -> list[Solid]:
        """All solids of a state: "reference", "query" or "auxiliary"."""
        objs = [o.solid for o in self.objects if state == "auxiliary" or state in o.states]
        return self.structure + objs

    def objects_only_in_auxiliary(self, state: str) -> list[Solid]:
        """Solids the auxiliary state adds to ``state`` (the disappeared objects for the query)."""
        return [o.solid for o in self.objects if state not in o.states]

    @property
    def changed_ids(self) -> dict[int, str]:
        return {o.id: o.change for o in self.objects if o.change}


def _furniture(rng: np.random.Generator, kind: str, instance: int, centre_xy, yaw: float,
               bank: tx.TextureBank) -> tuple[list[Solid], list[Surface]]:
    """Solids and support surfaces of one furniture piece (local x along its width)."""
    wood_tex = bank.add(tx.wood(rng) if rng.random() < 0.7 else tx.plaster(rng))
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s], [s, c]])
    cxy = np.asarray(centre_xy, float)
    solids, surfaces = [], []

    def part(local_xyz, size):
        xy = cxy + rot @ np.asarray(local_xyz[:2], float)
        solids.append(box(instance, [xy[0], xy[1], local_xyz[2]], size, yaw, wood_tex, (300, 300)))

    if kind in ("table", "low_table"):
        w, d = rng.uniform(1.0, 1.6), rng.uniform(0.6, 0.85)
        h = rng.uniform(0.7, 0.78) if kind == "table" else rng.uniform(0.4, 0.5)
        top = 0.04
        part([0, 0, h - top / 2], [w, d, top])
        for sx in (-1, 1):
            for sy in (-1, 1):
                part([sx * (w / 2 - 0.05), sy * (d / 2 - 0.05), (h - top) / 2], [0.05, 0.05, h - top])
        surfaces.append(Surface(cxy, np.array([w / 2, d / 2]), yaw, h, 0.4))
    elif kind == "cabinet":
        w, d, h = rng.uniform(0.8, 1.4), rng.uniform(0.45, 0.6), rng.uniform(0.8, 1.0)
        part([0, 0, h / 2], [w, d, h])
        surfaces.append(Surface(cxy, np.array([w / 2, d / 2]), yaw, h, 0.35))
    else:  # shelf: side panels and boards; objects on the lower boards fit under the next one
        w, d = rng.uniform(0.8, 1.3), rng.uniform(0.3, 0.4)
        boards = [0.05, 0.45, 0.85, 1.22]
        t = 0.03
        for sx in (-1, 1):
            part([sx * (w / 2 - t / 2), 0, boards[-1] / 2 + t / 2], [t, d, boards[-1] + t])
        part([0, -d / 2 + 0.01, boards[-1] / 2], [w - 2 * t, 0.02, boards[-1]])  # back panel
        for z in boards:
            part([0, 0.01, z], [w - 2 * t, d - 0.02, t])
        for z, z_next in zip(boards[:-1], boards[1:]):
            surfaces.append(Surface(cxy + rot @ np.array([0, 0.01]), np.array([w / 2 - t, d / 2 - 0.01]),
                                    yaw, z + t / 2, z_next - z - t - 0.02))
    return solids, surfaces


def _object_solid(spec: dict, instance: int, xy, z: float, yaw: float,
                  bank: tx.TextureBank) -> Solid:
    if spec["shape"] == "prism":
        return prism(instance, [xy[0], xy[1], z], spec["radius"], spec["height"], spec["sides"], yaw,
                     spec["side_tex"], spec["cap_tex"], tint=spec["tint"],
                     wrap_texture=bank.size(spec["side_tex"]))
    size = spec["size"]
    side, top = spec["side_tex"], spec["cap_tex"]
    fit = {k: bank.size(side) for k in range(4)}
    fit[4] = bank.size(top)
    return box(instance, [xy[0], xy[1], z + size[2] / 2], size, yaw, [side] * 4 + [top, top],
               tint=spec["tint"], fit=fit)


def _object_spec(rng: np.random.Generator, bank: tx.TextureBank) -> dict:
    """Shape, size and textures of one small object (placed later, possibly twice)."""
    shape = rng.choice(["box", "prism", "flat"], p=[0.45, 0.35, 0.2])
    side = bank.add(tx.label(rng) if rng.random() < 0.55 else tx.photo_crop(rng))
    cap = bank.add(tx.photo_crop(rng) if rng.random() < 0.5 else tx.label(rng, 192, 192))
    spec = {"shape": str(shape), "side_tex": side, "cap_tex": cap,
            "tint": np.clip(rng.normal(1.0, 0.08, 3), 0.8, 1.15)}
    if shape == "prism":
        spec.update(radius=rng.uniform(0.035, 0.11), height=rng.uniform(0.07, 0.3),
                    sides=int(rng.choice([3, 4, 5, 6, 8, 12, 16])))
        spec["footprint"] = spec["radius"]
    else:
        if shape == "box":
            size = [rng.uniform(0.07, 0.3), rng.uniform(0.07, 0.3), rng.uniform(0.05, 0.28)]
        else:
            size = [rng.uniform(0.14, 0.34), rng.uniform(0.12, 0.28), rng.uniform(0.012, 0.045)]
        spec["size"] = np.array(size)
        spec["footprint"] = 0.5 * float(np.hypot(size[0], size[1]))
    spec["height"] = spec.get("height", spec.get("size", [0, 0, 0])[2])
    return spec


class _Placer:
    """Non-overlapping placement of object footprints (discs) on support surfaces."""

    def __init__(self, surfaces: list[Surface], rng: np.random.Generator):
        self.surfaces, self.rng = surfaces, rng
        area = np.array([4 * s.half[0] * s.half[1] for s in surfaces])
        self.p = area / area.sum()
        self.placed: list[tuple[int, np.ndarray, float]] = []  # (surface, xy, radius)

    def place(self, radius: float, height: float, accept=None, tries: int = 400):
        """A free spot (xy, z) for a footprint disc, or None; ``accept(xyz)`` may veto spots."""
        for _ in range(tries):
            k = int(self.rng.choice(len(self.surfaces), p=self.p))
            s = self.surfaces[k]
            if s.clearance < height or np.any(s.half < radius + 0.01):
                continue
            local = self.rng.uniform(-(s.half - radius - 0.01), s.half - radius - 0.01)
            xy = s.to_world(local)
            if accept is not None and not accept(np.array([xy[0], xy[1], s.z + height / 2])):
                continue
            if all(j != k or np.linalg.norm(xy - q) > radius + r + 0.02 for j, q, r in self.placed):
                self.placed.append((k, xy, radius))
                return xy, s.z
        return None


def make_room(rng: np.random.Generator) -> Room:
    """An empty room: walls, furniture along them and posters (objects come with ``populate``)."""
    bank = tx.TextureBank()
    size = np.array([rng.uniform(4.5, 7.0), rng.uniform(4.0, 6.0), rng.uniform(2.5, 3.0)])
    floor = bank.add(tx.wood(rng) if rng.random() < 0.5 else tx.tiles(rng))
    wall = bank.add(tx.plaster(rng) if rng.random() < 0.6 else tx.brick(rng))
    ceiling = bank.add(tx.plaster(rng))
    structure = room(ROOM_ID, size, {"floor": floor, "wall": wall, "ceiling": ceiling})

    # furniture along the four walls, leaving the centre free for the cameras
    surfaces: list[Surface] = []
    fid = FURNITURE_ID
    for wall_k, (length, yaw) in enumerate([(size[0], 0.0), (size[1], np.pi / 2), (size[0], np.pi),
                                            (size[1], -np.pi / 2)]):
        # pieces on the x walls reach into the corners; those on the y walls keep clear of them
        margin = 0.15 if wall_k % 2 == 0 else 1.0
        pos = margin
        while pos < length - margin:
            kind = str(rng.choice(["table", "shelf", "cabinet", "low_table", "gap"], p=[0.3, 0.25, 0.2, 0.1, 0.15]))
            width = 1.7 if kind != "gap" else rng.uniform(0.3, 0.8)
            if kind != "gap" and pos + width < length - margin:
                along = pos + width / 2
                depth_off = 0.45
                xy = {0: [along, depth_off], 1: [size[0] - depth_off, along],
                      2: [size[0] - along, size[1] - depth_off], 3: [depth_off, size[1] - along]}[wall_k]
                solids, surf = _furniture(rng, kind, fid, xy, yaw, bank)
                structure += solids
                surfaces += surf
                fid += 1
            pos += width + rng.uniform(0.1, 0.4)
    # photo posters on the walls (just in front of them), not overlapping each other
    hung: list[tuple[int, float, float, float, float]] = []
    for k in range(int(rng.integers(5, 11))):
        img = bank.photo(int(rng.integers(len(tx.photographs()))))
        w_img, h_img = bank.size(img)
        width = rng.uniform(0.5, 1.1)
        height = min(width * h_img / w_img, size[2] - 1.2)
        width = height * w_img / h_img
        wall_k = int(rng.integers(4))
        wall_len = size[0] if wall_k % 2 == 0 else size[1]
        if wall_len < 0.8 + width:
            continue
        along = rng.uniform(0.4 + width / 2, wall_len - 0.4 - width / 2)
        z = rng.uniform(0.95 + height / 2, size[2] - 0.15 - height / 2)
        if any(w == wall_k and abs(a - along) < (wd + width) / 2 and abs(zz - z) < (hd + height) / 2
               for w, a, zz, wd, hd in hung):
            continue
        hung.append((wall_k, along, z, width, height))
        xy, yaw = {0: ([along, 0.006], 0.0), 1: ([size[0] - 0.006, along], np.pi / 2),
                   2: ([size[0] - along, size[1] - 0.006], np.pi), 3: ([0.006, size[1] - along], -np.pi / 2)}[wall_k]
        structure.append(box(POSTER_ID + k, [xy[0], xy[1], z], [width, 0.01, height], yaw, img,
                             fit={2: (w_img, h_img)}))  # face 2 (+y in the box frame) faces the room

    return Room(size, bank, structure, surfaces)


def populate(rng: np.random.Generator, conf: dict, rm: Room, seen_by_query, seen_by_reference) -> None:
    """Place the static and changed objects. Changed objects go only where the recordings see
    them: appeared ones in the query's view, disappeared ones in both (so their absence shows
    in the query and their presence in the reference). ``seen_by_*(xyz) -> bool``."""
    lo, hi = conf["changes"]
    n_changes = int(rng.integers(lo, hi + 1))
    kinds = []
    count = 0
    while count < n_changes:
        kind = str(rng.choice(["appear", "disappear", "relocate"], p=[0.35, 0.35, 0.3]))
        if kind == "relocate" and n_changes - count < 2:
            continue
        kinds.append(kind)
        count += 2 if kind == "relocate" else 1
    rm.changes_requested = n_changes
    n_objects = int(rng.integers(conf["objects"][0], conf["objects"][1] + 1))
    n_static = max(n_objects - n_changes, 5)
    placer = _Placer(rm.surfaces, rng)
    next_id = 1
    seen_by_both = lambda p: seen_by_query(p) and seen_by_reference(p)  # noqa: E731
    accept = {"appeared": seen_by_query, "disappeared": seen_by_both, None: None}

    def add(spec, states, change=None):
        nonlocal next_id
        spot = placer.place(spec["footprint"], spec["height"], accept[change])
        if spot is None:
            return None
        xy, z = spot
        obj = SceneObject(next_id, spec["shape"], _object_solid(spec, next_id, xy, z, rng.uniform(0, 2 * np.pi),
                                                                rm.textures),
                          set(states), change)
        rm.objects.append(obj)
        next_id += 1
        return obj

    for kind in kinds:  # changed objects first, so they get their places
        spec = _object_spec(rng, rm.textures)
        if kind == "appear":
            add(spec, {"query"}, APPEARED)
        elif kind == "disappear":
            add(spec, {"reference"}, DISAPPEARED)
        else:
            old = add(spec, {"reference"}, DISAPPEARED)
            if old is not None:
                new = add(spec, {"query"}, APPEARED)
                if new is not None:
                    old.twin, new.twin = new.id, old.id
    for _ in range(50):  # top up with single changes where a placement failed
        if len(rm.changed_ids) >= n_changes:
            break
        if rng.random() < 0.5:
            add(_object_spec(rng, rm.textures), {"query"}, APPEARED)
        else:
            add(_object_spec(rng, rm.textures), {"reference"}, DISAPPEARED)
    for _ in range(n_static):
        add(_object_spec(rng, rm.textures), {"reference", "query"})
