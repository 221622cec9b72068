"""Temporal consistency: a Viterbi path over each query frame's verified candidates.

Consecutive query frames should see nearby target frames, but two recordings may diverge, so a
jump costs a fixed, bounded price instead of being forbidden."""

from __future__ import annotations

import numpy as np

confs = {"viterbi": {"jump_cost": 1.5, "step_scale": 3.0, "min_inliers": 25}}


def viterbi(candidates: list[np.ndarray], scores: list[np.ndarray], conf: dict, step: float) -> list[int]:
    """Index into ``candidates[t]`` chosen for each t. ``scores`` are verified inlier counts;
    ``step`` is the expected target-frame advance per query frame."""
    unary = [-np.log1p(s.astype(float)) for s in scores]
    cost = unary[0].copy()
    back = []
    for t in range(1, len(candidates)):
        d = np.abs(candidates[t][:, None] - candidates[t - 1][None] - step)  # (k_t, k_{t-1})
        trans = np.minimum(d / max(conf["step_scale"] * max(abs(step), 1.0), 1e-9), 1.0) * conf["jump_cost"]
        total = cost[None] + trans
        back.append(total.argmin(1))
        cost = total.min(1) + unary[t]
    path = [int(cost.argmin())]
    for b in reversed(back):
        path.append(int(b[path[-1]]))
    return path[::-1]
