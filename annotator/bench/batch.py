"""``annotate bench batch``: pairs per hour of ``annotate batch pair`` for each number of workers, on
generated pairs (oracle prompts), each run cold in a fresh output folder (Ray started by the caller)."""

from __future__ import annotations

import time
from pathlib import Path

from annotator import batch
from annotator.eval.labels import write_oracle_prompts
from annotator.synth import generate


def main(pairs: int, frames: list[int], workers: list[int], seed: int, work: Path, progress: bool = True) -> dict:
    from pipelines.pair import pipeline

    conf = generate.make_conf("default", frames=frames)
    generated = generate.main(conf, Path(work) / "pairs", pairs=pairs, seed=seed, progress=progress)
    for pair in generated:
        write_oracle_prompts(pair)
    jobs = {p.name: pipeline.Job(pipeline.Inputs.for_generated_pair(p, prompts=p / "prompts.json"),
                                 pipeline.make_conf("default", "homography")) for p in generated}
    rows = []
    for n in workers:
        t0 = time.perf_counter()
        outcomes = batch.pair(jobs, Path(work) / f"out_{n}_{time.time_ns()}", n, progress)
        seconds = time.perf_counter() - t0
        rows.append({"workers": n, "pairs": pairs, "seconds": round(seconds, 1),
                     "pairs_per_hour": round(3600 * pairs / seconds, 1),
                     "failed": sum(o.status == "failed" for o in outcomes)})
    return {"frames": frames, "rows": rows}


def table(res: dict) -> str:
    return "\n".join(f"{r['workers']} worker(s): {r['pairs']} pairs of {res['frames'][0]}-{res['frames'][1]} frames "
                     f"in {r['seconds']:.0f} s = {r['pairs_per_hour']:.0f} pairs/hour" +
                     (f" ({r['failed']} failed)" if r["failed"] else "") for r in res["rows"])
