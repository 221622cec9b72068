"""Training data for VSCDNet: generated pairs, packed once into arrays, sampled with augmentation.

Splits are disjoint generator seeds; evaluation refuses them (``evaluate.check_held_out``).
A packed pair holds every reference and query frame at the model's input size, the query's
change masks (area coverage) and the exact view overlap query × reference from the generator's
depth and poses (the target of the optional alignment loss)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from annotator.io.atomic import atomic_dir
from annotator.io.labels import LabelSet
from annotator.io.recording import open_recording
from annotator.matching.groundtruth import overlap_matrix
from annotator.synth import generate
from vscd_model import transforms

SPLITS = {  # name: (generator seed, preset)
    "train-default": (3_000_000, "default"),
    "train-hard": (3_100_000, "hard"),
    "val-default": (4_000_000, "default"),
    "val-hard": (4_100_000, "hard"),
}
PACK_VERSION = 1


def generate_split(split: str, pairs: int, cache: Path, synth: dict | None = None, progress: bool = True) -> list[Path]:
    """The split's pairs under ``cache/pairs/<split>`` (generated once; ``synth`` overrides the preset)."""
    seed, preset = SPLITS[split]
    return generate.main(generate.make_conf(preset, **(synth or {})), cache / "pairs" / split, pairs=pairs,
                         seed=seed, progress=progress)


@dataclass
class PackedPair:
    name: str
    ref: np.ndarray       # (N_r, S, S, 3) uint8
    query: np.ndarray     # (N_q, S, S, 3) uint8
    masks: np.ndarray     # (N_q, S, S) float32 change coverage
    overlap: np.ndarray   # (N_q, N_r) view overlap in [0, 1]


def read_frames(path: Path) -> list[np.ndarray]:
    return [f for _, f in open_recording(path).frames()]


def pack(pair: Path, size: int, cache: Path) -> PackedPair:
    """Pack (or load the packed) generated pair at input size ``size``."""
    out = cache / "packed" / f"{pair.parent.name}_{pair.name}_{size}_v{PACK_VERSION}"
    if not (out / "ref.npy").is_file():
        labels = LabelSet.open(pair / "gt")
        query = read_frames(pair / "query.mp4")
        with atomic_dir(out) as tmp:
            np.save(tmp / "ref.npy", transforms.resize_frames(read_frames(pair / "reference.mp4"), size))
            np.save(tmp / "query.npy", transforms.resize_frames(query, size))
            np.save(tmp / "masks.npy", transforms.resize_masks([labels.mask(f) for f in range(len(query))], size)
                    .astype(np.float16))
            np.save(tmp / "overlap.npy", overlap_matrix(pair, "query", "reference", step=16).astype(np.float32))
    load = lambda k: np.load(out / f"{k}.npy")  # noqa: E731
    return PackedPair(pair.name, load("ref"), load("query"), load("masks").astype(np.float32), load("overlap"))


def pack_all(pairs: list[Path], size: int, cache: Path, progress: bool = True) -> list[PackedPair]:
    return [pack(p, size, cache) for p in tqdm(pairs, desc="pack pairs", disable=not progress)]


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


class KeyframeSampler:
    """Random training samples: a random stretch of the query video (a third to all of it) with
    ``query_frames`` keyframes, ``ref_frames`` reference keyframes over the same stretch widened
    by 15 % (the paths are unsynchronised, so the match is not exactly there), random horizontal
    flip and time reversal of both, an independent photometric change per video."""

    def __init__(self, pairs: list[PackedPair], query_frames: int, ref_frames: int, seed: int):
        self.pairs, self.tq, self.tr = pairs, query_frames, ref_frames
        self.rng = np.random.default_rng(seed)

    def sample(self) -> Sample:
        rng = self.rng
        p = self.pairs[rng.integers(len(self.pairs))]
        span = rng.uniform(0.33, 1.0)
        lo = rng.uniform(0, 1 - span)
        qi = span_indices(rng, len(p.query), self.tq, lo, lo + span)
        ri = span_indices(rng, len(p.ref), self.tr, max(0, lo - 0.15), min(1, lo + span + 0.15))
        ref, query, masks = p.ref[ri], p.query[qi], p.masks[qi]
        overlap = p.overlap[np.ix_(qi, ri)]
        if rng.random() < 0.5:
            ref, query, masks = ref[:, :, ::-1], query[:, :, ::-1], masks[:, :, ::-1]
        if rng.random() < 0.5:
            ref, query, masks, overlap = ref[::-1], query[::-1], masks[::-1], overlap[::-1, ::-1]
        return Sample(_photometric(rng, ref), _photometric(rng, query), np.ascontiguousarray(masks),
                      np.ascontiguousarray(overlap))


def keyframe_sample(p: PackedPair, count: int) -> Sample:
    """The evaluation protocol: ``count`` keyframes of each video, linspace(0, L-1, T).round()."""
    qi = np.linspace(0, len(p.query) - 1, count).round().astype(int)
    ri = np.linspace(0, len(p.ref) - 1, count).round().astype(int)
    return Sample(p.ref[ri], p.query[qi], p.masks[qi], p.overlap[np.ix_(qi, ri)])
