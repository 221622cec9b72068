"""Stage: match every query frame to a frame of another recording (auxiliary or reference).

Artefacts: ``<out>/matches/query_to_<target>.json`` (one record per query frame) and
``query_to_<target>.verified.npz`` (the verified keypoint matches of every pair tried, for the
warp stages), keyed on the settings, both recordings' features and the retrieval index.

Retrieval proposes candidates (VLAD top-k plus the top candidates of neighbouring query frames),
each candidate pair is verified geometrically once, and a Viterbi path picks a temporally
consistent choice. Cost is linear in the recording length: about (k + 4) verifications per
query frame, never all pairs. A frame whose choice has too few verified inliers is flagged.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from annotator.io.atomic import write_json
from annotator.io.cache import cached_npz
from annotator.matching import align, match, retrieval
from annotator.matching.features import FeatureSet
from annotator.matching.retrieval import RetrievalIndex
from annotator.threads import thread_map

confs = {"default": {"retrieval": retrieval.confs["vlad64"], "match": match.confs["mnn-ratio"],
                     "align": align.confs["viterbi"], "neighbour_frames": 2}}


@dataclass
class FrameMatch:
    """Which target frame sees what query frame ``query`` sees (working-frame indices)."""

    query: int
    target: int
    neighbourhood: list[int]  # verified target frames near ``target`` with enough inliers, best first
    inliers: int
    confidence: float  # inliers / (inliers + min_inliers), in [0, 1)
    flagged: bool  # no trustworthy match: review, do not use ``target`` blindly
    reason: str = ""
    candidates: dict[int, int] = field(default_factory=dict)  # verified target frame -> inliers


class PairVerifier:
    """Verifies (query frame, target frame) pairs once, keeping matches for the warp stages:
    ``saved`` holds those read from the stage's file, ``cache`` those verified in this run."""

    def __init__(self, conf: dict, query: FeatureSet, target: FeatureSet, image_size: tuple[int, int],
                 saved: dict[tuple[int, int], match.VerifiedMatches] | None = None):
        self.conf, self.query, self.target, self.size = conf, query, target, image_size
        self.saved = saved or {}
        self.cache: dict[tuple[int, int], match.VerifiedMatches] = {}

    def __call__(self, i: int, j: int) -> match.VerifiedMatches:
        if (i, j) in self.saved:
            return self.saved[(i, j)]
        if (i, j) not in self.cache:
            m = match.match_descriptors(self.conf, self.query.descriptors(i), self.target.descriptors(j))
            self.cache[(i, j)] = match.verify(self.conf, self.query.keypoints(i), self.target.keypoints(j), m,
                                              self.size)
        return self.cache[(i, j)]


def _slope(best: np.ndarray) -> float:
    """Theil–Sen slope of the best target index against the query index (robust to outliers)."""
    n = len(best)
    if n < 2:
        return 1.0
    i, j = np.triu_indices(n, 1)
    sel = np.random.default_rng(0).choice(len(i), min(len(i), 4000), replace=False)
    return float(np.median((best[j[sel]] - best[i[sel]]) / (j[sel] - i[sel])))


def match_frames(conf: dict, query: FeatureSet, target: FeatureSet, g_query: np.ndarray, g_target: np.ndarray,
                 image_size: tuple[int, int]) -> tuple[list[FrameMatch], PairVerifier]:
    idx, _ = retrieval.top_k(g_query, g_target, conf["retrieval"]["top_k"])
    T = len(idx)
    nb = conf["neighbour_frames"]
    cands = []
    for t in range(T):
        near = idx[max(0, t - nb):t + nb + 1, :2].ravel()  # neighbours' best guesses
        cands.append(np.unique(np.concatenate([idx[t], near])))
    verifier = PairVerifier(conf["match"], query, target, image_size)
    scores = list(thread_map(lambda t: np.array([verifier(t, int(j)).num_inliers for j in cands[t]]), range(T)))
    best = np.array([c[s.argmax()] for c, s in zip(cands, scores)], float)
    path = align.viterbi(cands, scores, conf["align"], _slope(best))
    min_inl = conf["align"]["min_inliers"]
    out = []
    for t, (c, s, k) in enumerate(zip(cands, scores, path)):
        j, inl = int(c[k]), int(s[k])
        near = [(int(cj), int(sj)) for cj, sj in zip(c, s) if abs(int(cj) - j) <= 3 and sj >= min_inl]
        neighbourhood = [cj for cj, _ in sorted(near, key=lambda x: -x[1])] or [j]
        flagged = inl < min_inl
        out.append(FrameMatch(t, j, neighbourhood, inl, round(inl / (inl + min_inl), 4), flagged,
                              f"only {inl} verified inliers (< {min_inl})" if flagged else "",
                              {int(cj): int(sj) for cj, sj in zip(c, s)}))
    return out, verifier


def main(conf: dict, query: FeatureSet, target: FeatureSet, index: RetrievalIndex, target_name: str,
         image_size: tuple[int, int], out: Path) -> tuple[list[FrameMatch], PairVerifier]:
    """Match every query frame to ``target`` (reused while the inputs are unchanged): the records in
    ``query_to_<target>.json``, the verified matches in the ``.verified.npz`` beside it (written last, with the key)."""
    path = Path(out) / "matches" / f"query_to_{target_name}.json"
    key = {"conf": conf, "features": [query.key, target.key], "retrieval": index.key}

    def load(v) -> tuple[list[FrameMatch], PairVerifier]:
        d = json.loads(path.read_text())
        if d.get("key") != key:
            raise ValueError("the records are not the verified matches' (a run cut off between the two)")
        ms = [FrameMatch(**{**m, "candidates": {int(k): v for k, v in m["candidates"].items()}}) for m in d["matches"]]
        bounds = np.concatenate([[0], np.cumsum(v["sizes"])])
        indices = v["matches"].astype(np.int64)
        saved = {(int(i), int(j)): match.VerifiedMatches(indices[a:b], v["inliers"][a:b])
                 for (i, j), a, b in zip(v["pairs"], bounds[:-1], bounds[1:])}
        return ms, PairVerifier(conf["match"], query, target, image_size, saved)

    def build() -> tuple[tuple[list[FrameMatch], PairVerifier], dict[str, np.ndarray]]:
        ms, verifier = match_frames(conf, query, target, index.descriptors["query"], index.descriptors[target_name],
                                    image_size)
        write_json(path, {"key": key, "matches": [asdict(m) for m in ms]})
        pairs = sorted(verifier.cache)
        return (ms, verifier), {
            "pairs": np.array(pairs, np.int64).reshape(-1, 2),
            "sizes": np.array([len(verifier.cache[p].matches) for p in pairs], np.int64),
            "matches": _compact(np.concatenate([verifier.cache[p].matches for p in pairs]).reshape(-1, 2)),
            "inliers": np.concatenate([verifier.cache[p].inliers for p in pairs]).astype(bool) if pairs
            else np.zeros(0, bool)}

    return cached_npz(path.with_suffix(".verified.npz"), key, load, build, "match", "matching again")


def _compact(indices: np.ndarray) -> np.ndarray:
    """Keypoint indices in 16 bits when they fit (they do at the default 2048 keypoints per frame)."""
    return indices.astype(np.uint16 if indices.size == 0 or indices.max() < 65535 else np.int32)


