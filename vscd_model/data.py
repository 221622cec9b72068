"""Training data for VSCDNet: generated pairs, packed once into arrays, sampled with augmentation.

Splits are disjoint generator seeds; evaluation refuses them (``evaluate.check_held_out``).
A packed pair holds every reference and query frame at the model's input size, the query's
change masks (area coverage) and the exact view overlap query × reference from the generator's
depth and poses (the target of the optional alignment loss), and, for the optional flow loss,
each frame's depth on a coarse grid with the cameras' poses."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from annotator.errors import CACHE_ERRORS, InputError, warn
from annotator.ingest import keyframe_indices
from annotator.geometry import PinholeCamera, backproject_depth, project
from annotator.io.atomic import atomic_dir, atomic_file
from annotator.io.labels import LabelSet
from annotator.io.pairs import read_meta
from annotator.io.recording import open_recording
from annotator.synth.groundtruth import depth_map, overlap_matrix
from annotator.synth import generate
from vscd_model import transforms

SPLITS = {  # name: (generator seed, preset)
    "train-default": (3_000_000, "default"),
    "train-hard": (3_100_000, "hard"),
    "val-default": (4_000_000, "default"),
    "val-hard": (4_100_000, "hard"),
    # on the real sweep REAL/redkitchen (its training part; objects cut from REAL's training photos)
    "train-backdrop": (5_000_000, "backdrop"),
    "train-backdrop-nochange": (5_100_000, "backdrop"),  # stretches of the sweep far apart in time, nothing moved
    "val-backdrop": (5_200_000, "backdrop"),
    # the same under a new directional light on the query (its shading follows the depth) and a stronger colour
    # change: the real lighting changes of the no-change photo sets are local, not one gain for the frame
    "train-backdrop-relit": (5_300_000, "backdrop"),
    "train-backdrop-nochange-relit": (5_400_000, "backdrop"),
    "val-backdrop-nochange-relit": (5_500_000, "backdrop"),  # so the calibration sees false alarms
    "val-backdrop-nochange": (5_600_000, "backdrop"),  # the same under the sweep's own light
    # the reference stretch drawn among those whose frames see the query's surfaces from the most different
    # directions (annotate synth --viewpoint 1): the held-out pairs and the real revisits are wider than the draw
    "train-backdrop-wide": (5_700_000, "backdrop"),
}
NO_CHANGE = {"changes": [0, 0], "objects": [0, 2]}
RELIT = {"relight": 0.8, "lighting_change": 0.6}
SPLIT_SYNTH = {"train-backdrop-nochange": NO_CHANGE, "train-backdrop-relit": RELIT,
               "train-backdrop-nochange-relit": {**NO_CHANGE, **RELIT}, "train-backdrop-wide": {"viewpoint": 1.0},
               "val-backdrop-nochange-relit": {**NO_CHANGE, **RELIT}, "val-backdrop-nochange": NO_CHANGE}
BACKDROP_SWEEP = "redkitchen"  # under the real_train folder
NOCHANGE_PHOTOS = "hope_nochange"  # REAL/hope_nochange/scene_NNNN/*.jpg: photos of one scene, nothing moved
NOCHANGE_TRAIN_SCENES = 3  # the first three scenes train; the rest are held out (``evaluate.evaluate_no_change``)
PACK_VERSION = 1
DEPTH_GRID = 64  # depth is packed at 64×64, resized to the token grid when flow targets are made


def generate_split(split: str, pairs: int, cache: Path, synth: dict | None = None, progress: bool = True,
                   real: Path | None = None) -> list[Path]:
    """The split's pairs under ``cache/pairs/<split>`` (generated once; ``synth`` overrides the preset; the
    backdrop splits draw on the real data folder ``real``)."""
    seed, preset = SPLITS[split]
    overrides = {**(synth or {}), **SPLIT_SYNTH.get(split, {})}
    if preset == "backdrop":
        if real is None:
            raise InputError(f"the {split} pairs are drawn on real frames: give --real DIR "
                             "(e.g. ../shared/data/real_train)")
        conf = backdrop_conf(real, "train", **{k: v for k, v in overrides.items() if k in generate.confs["backdrop"]})
    else:
        conf = generate.make_conf(preset, **overrides)
    return generate.main(conf, cache / "pairs" / split, pairs=pairs, seed=seed, progress=progress)


def backdrop_conf(real: Path, split: str, **overrides) -> dict:
    """The generator's conf for pairs on the sweep of the real data folder ``real``, objects cut from its photos."""
    return generate.make_conf("backdrop", backdrop=Path(real) / BACKDROP_SWEEP, cutouts=real, split=split,
                              **overrides)


def no_change_scenes(real: Path, split: str) -> list[Path]:
    """The photo sets of ``REAL/hope_nochange`` of ``split`` ("train": the first NOCHANGE_TRAIN_SCENES, "test":
    the rest)."""
    scenes = sorted(p for p in (Path(real) / NOCHANGE_PHOTOS).glob("scene_*") if p.is_dir())
    if len(scenes) <= NOCHANGE_TRAIN_SCENES:
        raise InputError(f"{Path(real) / NOCHANGE_PHOTOS}: {len(scenes)} scene_NNNN folders; the no-change photo sets "
                         f"need more than {NOCHANGE_TRAIN_SCENES} (the first train, the rest are held out)")
    return scenes[:NOCHANGE_TRAIN_SCENES] if split == "train" else scenes[NOCHANGE_TRAIN_SCENES:]


def scene_photos(scene: Path) -> list[np.ndarray]:
    photos = [f for _, f in open_recording(Path(scene)).frames()]
    if len(photos) < 2:
        raise InputError(f"{scene}: {len(photos)} photo(s); a no-change set needs two or more of one scene")
    return photos


@dataclass
class PackedPair:
    name: str
    ref: np.ndarray       # (N_r, S, S, 3) uint8
    query: np.ndarray     # (N_q, S, S, 3) uint8
    masks: np.ndarray     # (N_q, S, S) float32 change coverage
    overlap: np.ndarray   # (N_q, N_r) view overlap in [0, 1]
    ref_tokens: np.ndarray | None = None     # (N_r, D, h, w) float16, a frozen encoder's tokens
    query_tokens: np.ndarray | None = None
    geometry: "PairGeometry | None" = None


@dataclass
class PairGeometry:
    """Exact geometry of a generated pair, for flow targets: the camera (of the squashed square
    frame), cam_from_world poses and depth on a DEPTH_GRID² grid per frame."""

    camera: PinholeCamera
    ref_poses: np.ndarray    # (N_r, 4, 4)
    query_poses: np.ndarray  # (N_q, 4, 4)
    ref_depth: np.ndarray    # (N_r, G, G) float32 metres, 0 = none
    query_depth: np.ndarray


def pack_geometry(pair: Path, out: Path) -> PairGeometry:
    """The pair's geometry, its depth grids packed once under ``out``."""
    cams = json.loads((pair / "gt" / "cameras.json").read_text())
    path = out / "depth.npz"
    if not path.is_file():
        grids = {rec: np.stack([cv2.resize(depth_map(pair, rec, i), (DEPTH_GRID, DEPTH_GRID),
                                           interpolation=cv2.INTER_NEAREST) for i in range(len(cams[rec]))])
                 for rec in ("reference", "query")}
        with atomic_file(path) as tmp:
            np.savez(tmp, ref=grids["reference"].astype(np.float16), query=grids["query"].astype(np.float16))
    depth = np.load(path)
    camera = PinholeCamera.from_dict(cams["camera"]).scaled(DEPTH_GRID, DEPTH_GRID)
    return PairGeometry(camera, np.array(cams["reference"]), np.array(cams["query"]),
                        depth["ref"].astype(np.float32), depth["query"].astype(np.float32))


def token_flow(geometry: PairGeometry, query_index: np.ndarray, ref_index: np.ndarray,
               grid: int) -> tuple[np.ndarray, np.ndarray]:
    """Exact flow from query frames to reference frames at the token grid (``grid``²), in token
    units (dx, dy), the convention of ``correspondence.warp``: query token x corresponds to
    reference position x + flow. Returns (N, 2, grid, grid) flow and (N, grid, grid) validity
    (the surface point is inside the reference frame and visible there: depths agree within 5 %)."""
    camera = geometry.camera.scaled(grid, grid)
    ys, xs = np.mgrid[0:grid, 0:grid].astype(np.float32)
    flow = np.zeros((len(query_index), 2, grid, grid), np.float32)
    valid = np.zeros((len(query_index), grid, grid), bool)
    resize = lambda d: cv2.resize(d, (grid, grid), interpolation=cv2.INTER_NEAREST)  # noqa: E731
    for n, (q, r) in enumerate(zip(query_index, ref_index)):
        pts = backproject_depth(camera, geometry.query_poses[q], resize(geometry.query_depth[q])).reshape(-1, 3)
        uv, z = project(camera, geometry.ref_poses[r], pts)
        u, v = uv[:, 0].reshape(grid, grid), uv[:, 1].reshape(grid, grid)
        z = z.reshape(grid, grid)
        ok = np.isfinite(u) & np.isfinite(v) & (z > 0.05)
        ui = np.clip(np.round(np.where(ok, u, -1)), -1, grid).astype(int)
        vi = np.clip(np.round(np.where(ok, v, -1)), -1, grid).astype(int)
        ok &= (ui >= 0) & (ui < grid) & (vi >= 0) & (vi < grid)
        dr = resize(geometry.ref_depth[r])[np.clip(vi, 0, grid - 1), np.clip(ui, 0, grid - 1)]
        valid[n] = ok & (np.abs(dr - z) < 0.05 * z)
        flow[n, 0], flow[n, 1] = np.where(ok, u - xs, 0), np.where(ok, v - ys, 0)
    return flow, valid


def read_frames(path: Path) -> list[np.ndarray]:
    return [f for _, f in open_recording(path).frames()]


def _tokens(encoder, frames: np.ndarray) -> np.ndarray:
    return np.concatenate([encoder(transforms.to_tensor(frames[i:i + 16])).numpy().astype(np.float16)
                           for i in range(0, len(frames), 16)])


def pack(pair: Path, size: int, cache: Path, encoder=None, encoder_key: str = "") -> PackedPair:
    """Pack (or load the packed) generated pair at input size ``size``; with a frozen ``encoder``
    its tokens of every frame too (cached under ``encoder_key``)."""
    out = cache / "packed" / f"{pair.parent.name}_{pair.name}_{size}_v{PACK_VERSION}"
    packed, corrupt = None, False
    if (out / "ref.npy").is_file():
        try:
            packed = _load_packed(pair, out)
        except CACHE_ERRORS:  # a truncated or emptied file of an earlier run: pack again
            warn(f"{out}: corrupt packed pair; packing it again")
            corrupt = True
    if packed is None:
        labels = LabelSet.open(pair / "gt")
        recordings = read_meta(pair)["recordings"]
        query = read_frames(pair / recordings["query"]["path"])
        with atomic_dir(out, "pack", force=corrupt) as tmp:  # a corrupt one also holds the depth and tokens added
            np.save(tmp / "ref.npy", transforms.resize_frames(read_frames(pair / recordings["reference"]["path"]),
                                                              size))
            np.save(tmp / "query.npy", transforms.resize_frames(query, size))
            np.save(tmp / "masks.npy", transforms.resize_masks([labels.mask(f) for f in range(len(query))], size)
                    .astype(np.float16))
            np.save(tmp / "overlap.npy", overlap_matrix(pair, "query", "reference", step=16).astype(np.float32))
        packed = _load_packed(pair, out)
    return _with_tokens(packed, out, encoder, encoder_key)


def pack_no_change(scene: Path, size: int, cache: Path, encoder=None, encoder_key: str = "") -> list[PackedPair]:
    """A no-change photo set as packed pairs, one per ordered pair of photos (one the reference, another the
    query: the lighting and the viewpoint differ, nothing moved); masks all zero, no view overlap known (the
    alignment loss skips it) and no geometry (no flow loss). The photos are encoded once per scene."""
    scene = Path(scene)
    photos = transforms.resize_frames(scene_photos(scene), size)
    folder = cache / "packed" / f"nochange_{scene.parent.name}_{scene.name}_{size}_v{PACK_VERSION}"
    folder.mkdir(parents=True, exist_ok=True)
    whole = _with_tokens(PackedPair(scene.name, photos, photos, np.zeros((len(photos), size, size), np.float32),
                                    np.zeros((len(photos), len(photos)), np.float32)), folder, encoder, encoder_key)
    pick = lambda tokens, k: None if tokens is None else tokens[k:k + 1]  # noqa: E731
    return [PackedPair(f"{scene.name}#{i}-{j}", photos[i:i + 1], photos[j:j + 1], whole.masks[j:j + 1],
                       np.zeros((1, 1), np.float32), pick(whole.ref_tokens, i), pick(whole.query_tokens, j))
            for i in range(len(photos)) for j in range(len(photos)) if i != j]


def _with_tokens(packed: PackedPair, out: Path, encoder, encoder_key: str) -> PackedPair:
    """``packed`` with a frozen ``encoder``'s tokens of every frame (cached in ``out`` under ``encoder_key``)."""
    if encoder is not None:
        for rec in ("ref", "query"):
            path = out / f"{rec}_tokens_{encoder_key}.npy"
            tokens = None
            if path.is_file():
                try:
                    tokens = np.load(path)
                except CACHE_ERRORS:
                    warn(f"{path}: corrupt token cache; encoding again")
            if tokens is None:
                tokens = _tokens(encoder, getattr(packed, rec))
                with atomic_file(path) as tmp:
                    np.save(tmp, tokens)
            setattr(packed, f"{rec}_tokens", tokens)
    return packed


def _load_packed(pair: Path, out: Path) -> PackedPair:
    load = lambda k: np.load(out / f"{k}.npy")  # noqa: E731
    return PackedPair(pair.name, load("ref"), load("query"), load("masks").astype(np.float32), load("overlap"),
                      geometry=pack_geometry(pair, out))


def pack_all(pairs: list[Path], size: int, cache: Path, encoder=None, encoder_key: str = "",
             progress: bool = True) -> list[PackedPair]:
    return [pack(p, size, cache, encoder, encoder_key) for p in tqdm(pairs, desc="pack pairs", disable=not progress)]


def span_indices(rng: np.random.Generator, n: int, count: int, lo: float, hi: float) -> np.ndarray:
    """``count`` increasing frame indices spread over the fraction [lo, hi] of n frames, jittered."""
    a, b = lo * (n - 1), hi * (n - 1)
    base = np.linspace(a, b, count)
    step = (b - a) / max(count - 1, 1)
    return np.clip(np.round(base + rng.uniform(-0.4, 0.4, count) * step), 0, n - 1).astype(int)


def _photometric(rng: np.random.Generator, frames: np.ndarray) -> np.ndarray:
    """One lighting change per video: per-channel gain, gamma, offset, plus sensor noise."""
    x = frames.astype(np.float32) / 255
    x = x ** rng.uniform(0.75, 1.33) * rng.uniform(0.7, 1.3) * rng.uniform(0.9, 1.1, 3) + rng.uniform(-0.06, 0.06)
    x = x * 255 + rng.normal(0, rng.uniform(0, 4), x.shape)
    return np.clip(x, 0, 255).astype(np.uint8)


@dataclass
class Sample:
    ref: np.ndarray
    query: np.ndarray
    masks: np.ndarray
    overlap: np.ndarray
    ref_tokens: np.ndarray | None = None
    query_tokens: np.ndarray | None = None
    geometry: PairGeometry | None = None
    ref_index: np.ndarray | None = None    # the sampled frames' indices in the pair (for ``geometry``)
    query_index: np.ndarray | None = None


class KeyframeSampler:
    """Random training samples: ``query_frames`` keyframes over a random stretch of the query video
    (a third to all of it); ``ref_frames`` reference keyframes in temporal order, half of them
    near the best-overlap reference frame of a sampled query frame (the paths are unsynchronised:
    the same moment of the two videos often looks elsewhere, so a stretch of the reference would
    often hold no view of the query's), half anywhere; time reversal of both, a horizontal flip
    (not with a frozen encoder's cached tokens), an independent photometric change of each
    video's frames (for a frozen encoder: of the RGB the decoder sees)."""

    def __init__(self, pairs: list[PackedPair], query_frames: int, ref_frames: int, seed: int,
                 weights: np.ndarray | None = None):
        self.pairs, self.tq, self.tr = pairs, query_frames, ref_frames
        self.rng = np.random.default_rng(seed)
        self.p = None if weights is None else np.asarray(weights, float) / np.sum(weights)

    def sample(self) -> Sample:
        rng = self.rng
        p = self.pairs[rng.choice(len(self.pairs), p=self.p) if self.p is not None else rng.integers(len(self.pairs))]
        span = rng.uniform(0.33, 1.0)
        lo = rng.uniform(0, 1 - span)
        qi = span_indices(rng, len(p.query), self.tq, lo, lo + span)
        near = p.overlap[qi].argmax(1) + rng.integers(-2, 3, len(qi))
        near = rng.choice(near, self.tr // 2, replace=len(near) < self.tr // 2)
        anywhere = rng.integers(0, len(p.ref), self.tr - len(near))
        ri = np.sort(np.clip(np.concatenate([near, anywhere]), 0, len(p.ref) - 1))
        if rng.random() < 0.5:
            qi, ri = qi[::-1], ri[::-1]
        ref, query, masks = p.ref[ri], p.query[qi], p.masks[qi]
        tokens = (p.ref_tokens[ri], p.query_tokens[qi]) if p.ref_tokens is not None else (None, None)
        flipped = tokens[0] is None and rng.random() < 0.5  # cached tokens cannot be flipped
        if flipped:  # (and the exact geometry, unflipped, no longer fits: no flow targets)
            ref, query, masks = ref[:, :, ::-1], query[:, :, ::-1], masks[:, :, ::-1]
        return Sample(_photometric(rng, ref), _photometric(rng, query), np.ascontiguousarray(masks),
                      np.ascontiguousarray(p.overlap[np.ix_(qi, ri)]), *tokens,
                      geometry=None if flipped else p.geometry, ref_index=ri, query_index=qi)


def keyframe_sample(p: PackedPair, count: int) -> Sample:
    """The evaluation protocol: ``count`` keyframes of each video, linspace(0, L-1, T).round()."""
    qi = np.array(keyframe_indices(len(p.query), count))
    ri = np.array(keyframe_indices(len(p.ref), count))
    tokens = (p.ref_tokens[ri], p.query_tokens[qi]) if p.ref_tokens is not None else (None, None)
    return Sample(p.ref[ri], p.query[qi], p.masks[qi], p.overlap[np.ix_(qi, ri)], *tokens, geometry=p.geometry,
                  ref_index=ri, query_index=qi)
