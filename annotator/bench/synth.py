"""``annotate bench synth``: generation time per pair (ground truth and writing included)."""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

from annotator.synth import generate


def main(conf: dict, pairs: int, seed: int) -> dict:
    """Generate ``pairs`` pairs (seeds ``seed``, ``seed + 1`` ...) in a temporary folder and time each."""
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(pairs):
            t0 = time.perf_counter()
            (pair,) = generate.main(conf, Path(tmp) / str(i), pairs=1, seed=seed + i, progress=False)
            seconds = time.perf_counter() - t0
            meta = json.loads((pair / "meta.json").read_text())
            rows.append({"seconds": seconds, "frames": sum(r["frames"] for r in meta["recordings"].values())})
    times = [r["seconds"] for r in rows]
    return {"preset": conf["preset"], "size": conf["size"], "pairs": pairs, "rows": rows,
            "seconds_per_pair_mean": round(sum(times) / len(times), 3), "seconds_per_pair_max": round(max(times), 3),
            "ms_per_frame": round(1000 * sum(times) / sum(r["frames"] for r in rows), 2)}


def table(result: dict) -> str:
    return "\n".join(f"pair {i}: {r['seconds']:.2f} s for {r['frames']} frames "
                     f"({1000 * r['seconds'] / r['frames']:.1f} "
                     "ms/frame incl. ground truth and writing)" for i, r in enumerate(result["rows"]))
