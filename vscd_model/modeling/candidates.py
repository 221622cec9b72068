"""Stage 1: matched segment proposals and the reference candidate set S_t (no gradients).

The top-1 path ŝ(t) is cut into segments of near-diagonal progression
(|ŝ(t+1) − ŝ(t) − 1| ≤ δ), shorter than ``min_length`` dropped, longer than ``max_length``
split, optionally cut where A(t, ŝ(t)) falls below ``split_below``; uncovered t become
singletons. The anchor of t is the best reference within ``anchor_radius`` of its segment's
linear progression at t (from ŝ at the segment's first to ŝ at its last frame): segment-
consistent, so one frame's wrong top-1 inside a good segment does not become its anchor. (Read
literally, R(t) always holds ŝ(t) and the anchor would always be the top-1.) S_t = the anchor,
then the global top-K under P(t, ·), deduplicated, at most ``max_candidates``. Unlike the public
code, K is exactly the number of global candidates considered, so it matters.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class CandidateConf:
    delta: int = 2
    min_length: int = 2
    max_length: int = 5
    top_k: int = 4
    max_candidates: int = 6
    anchor_radius: int = 1
    split_below: float | None = None
    top1_only: bool = False


def matched_segments(top1: list[int], scores: list[float], conf: CandidateConf) -> list[tuple[int, int]]:
    """Inclusive query-index ranges covering every query index."""
    runs, start = [], 0
    for t in range(1, len(top1) + 1):
        broken = t == len(top1) or abs(top1[t] - top1[t - 1] - 1) > conf.delta
        if not broken and conf.split_below is not None:
            broken = scores[t] < conf.split_below
        if broken:
            runs.append((start, t - 1))
            start = t
    segments = []
    for a, b in runs:
        if b - a + 1 < conf.min_length:
            continue
        for s in range(a, b + 1, conf.max_length):
            segments.append((s, min(b, s + conf.max_length - 1)))
    covered = {t for a, b in segments for t in range(a, b + 1)}
    segments += [(t, t) for t in range(len(top1)) if t not in covered]
    return sorted(segments)


def candidate_sets(P: torch.Tensor, A: torch.Tensor, conf: CandidateConf) -> list[list[int]]:
    """S_t for every query keyframe t, anchor first."""
    P = P.detach().float()
    top1 = P.argmax(1).tolist()
    if conf.top1_only:
        return [[s] for s in top1]
    scores = A.detach().float().gather(1, P.argmax(1, keepdim=True))[:, 0].tolist()
    ranked = torch.argsort(P, dim=1, descending=True)[:, : conf.top_k].tolist()
    sets = []
    segments = matched_segments(top1, scores, conf)
    n_ref = P.shape[1]
    for t in range(P.shape[0]):
        a, b = next(seg for seg in segments if seg[0] <= t <= seg[1])
        if a == b:
            refs = [top1[t]]
        else:
            centre = round(top1[a] + (t - a) * (top1[b] - top1[a]) / (b - a))
            refs = list(range(max(0, centre - conf.anchor_radius), min(n_ref, centre + conf.anchor_radius + 1)))
        anchor = refs[int(P[t, refs].argmax())]
        chosen = [anchor]
        for s in ranked[t]:
            if s not in chosen and len(chosen) < conf.max_candidates:
                chosen.append(s)
        sets.append(chosen)
    return sets
