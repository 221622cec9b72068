"""Stage: global frame descriptors and candidate pairs by retrieval.

No pretrained network is available, so the descriptor is VLAD over RootSIFT with a vocabulary
learned (k-means) on the job's own recordings: residuals to the nearest word, summed per word,
intra-normalised, signed square root, L2. Similarity is the dot product."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from annotator.io.cache import cached_dir
from annotator.matching.features import FeatureSet

confs = {"vlad64": {"words": 64, "train_descriptors": 60000, "seed": 0, "top_k": 6}}


@dataclass
class Vocabulary:
    centres: np.ndarray  # (K, 128)

    @classmethod
    def learn(cls, conf: dict, feature_sets: list[FeatureSet]) -> "Vocabulary":
        rng = np.random.default_rng(conf["seed"])
        pool = np.concatenate([np.asarray(f.descriptors_all) for f in feature_sets]).astype(np.float32)
        if len(pool) < conf["words"]:
            raise ValueError("too few features to learn a vocabulary")
        sample = pool[rng.choice(len(pool), min(len(pool), conf["train_descriptors"]), replace=False)]
        cv2.setRNGSeed(conf["seed"])
        criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-4)
        _, _, centres = cv2.kmeans(sample, conf["words"], None, criteria, 1, cv2.KMEANS_PP_CENTERS)
        return cls(centres.astype(np.float32))

    def vlad(self, descriptors: np.ndarray) -> np.ndarray:
        K, D = self.centres.shape
        out = np.zeros((K, D), np.float32)
        if len(descriptors):
            d = descriptors.astype(np.float32)
            dist = (d ** 2).sum(1)[:, None] - 2 * d @ self.centres.T + (self.centres ** 2).sum(1)[None]
            word = dist.argmin(1)
            np.add.at(out, word, d - self.centres[word])
        out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-7)  # intra-normalisation
        out = np.sign(out) * np.sqrt(np.abs(out))
        flat = out.ravel()
        return flat / max(np.linalg.norm(flat), 1e-7)


def global_descriptors(vocab: Vocabulary, features: FeatureSet) -> np.ndarray:
    return np.stack([vocab.vlad(features.descriptors(i)) for i in range(len(features))])


def top_k(query: np.ndarray, database: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices (T_q, k) and similarities of the k most similar database frames per query frame."""
    sim = query @ database.T
    k = min(k, database.shape[0])
    idx = np.argsort(-sim, axis=1)[:, :k]
    return idx, np.take_along_axis(sim, idx, 1)


@dataclass
class RetrievalIndex:
    """The stage's artefact (``<out>/retrieval/``): the vocabulary learned once over every
    recording of the job, and each recording's global frame descriptors."""

    root: Path
    key: dict
    vocabulary: Vocabulary
    descriptors: dict[str, np.ndarray]  # recording -> (frames, K * 128)


def main(conf: dict, features: dict[str, FeatureSet], out: Path) -> RetrievalIndex:
    """Learn the vocabulary over ``features`` (in the given order) and describe every frame;
    reused while the settings and every recording's features are unchanged."""
    root = Path(out) / "retrieval"
    key = {"conf": conf, "features": [[name, f.key] for name, f in features.items()]}

    def build(tmp: Path) -> None:
        vocab = Vocabulary.learn(conf, list(features.values()))
        np.save(tmp / "vocabulary.npy", vocab.centres)
        for name, f in features.items():
            np.save(tmp / f"global_{name}.npy", global_descriptors(vocab, f))

    return cached_dir(root, key, lambda root: _load(root, key, list(features)), build, "retrieval", "retrieval",
                      "learning the vocabulary again")


def _load(root: Path, key: dict, names: list[str]) -> RetrievalIndex:
    return RetrievalIndex(root, key, Vocabulary(np.load(root / "vocabulary.npy")),
                          {name: np.load(root / f"global_{name}.npy") for name in names})
