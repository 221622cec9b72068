"""``annotate bench pair``: query frames per second of the labelling job, per stage and end to end,
and its peak memory, on a generated triple (oracle prompts: one box per changed object; or, with
``proposals``, the automatic mode: no prompts). The job runs cold (fresh caches) in a child process,
so its peak memory is its own."""

from __future__ import annotations

import json
import resource
import subprocess
import sys
import time
from pathlib import Path

from annotator.eval.labels import write_oracle_prompts
from annotator.synth import generate


def _run(args: dict) -> dict:
    from pipelines.pair import pipeline

    pair = Path(args["pair"])
    inputs = pipeline.Inputs.for_generated_pair(pair, prompts=None if args["proposals"] else pair / "prompts.json",
                                                proposals=args["proposals"])  # auto: no prompts
    t0 = time.perf_counter()
    conf = pipeline.make_conf("default", args["warp"], segment_every=args["segment_every"])
    result = pipeline.main(conf, inputs, Path(args["out"]), progress=False)
    return {"seconds": result.summary["seconds"], "total_s": round(time.perf_counter() - t0, 2),
            "segment_every": conf["propagate"]["segment_every"],
            "frames": result.summary["frames"], "objects": result.summary["objects"],
            "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)}


def main(frames: int, size: list[int], changes: int, seed: int, warp: str, work: Path, progress: bool = True,
         proposals: bool = False, segment_every: int | None = None) -> dict:
    conf = generate.make_conf("default", size=size, frames=[frames, frames], changes=[changes, changes])
    (pair,) = generate.main(conf, Path(work) / f"pairs_{frames}", pairs=1, seed=seed, progress=progress)
    write_oracle_prompts(pair)
    out = Path(work) / f"run_{frames}_{warp}_{time.time_ns()}"
    proc = subprocess.run([sys.executable, "-m", "annotator.bench.pair", json.dumps(
        {"pair": str(pair), "out": str(out), "warp": warp, "proposals": proposals, "segment_every": segment_every})],
        capture_output=True, text=True)
    if proc.returncode:
        raise RuntimeError(f"benchmark process failed:\n{proc.stderr[-2000:]}")
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    res.update(size=size, warp=warp, proposals=proposals, query_fps=round(res["frames"] / res["total_s"], 2),
               fps_per_stage={k: round(res["frames"] / v, 1) if v else None for k, v in res["seconds"].items()})
    return res


def table(res: dict) -> str:
    stages = ", ".join(f"{k} {v:.1f} s" for k, v in res["seconds"].items())
    proposals = ", proposals only (no prompts)" if res["proposals"] else ", oracle prompts"
    return (f"{res['frames']} query frames at {res['size'][0]}x{res['size'][1]}, {res['objects']} objects, warp "
            f"{res['warp']}{proposals}, segmenter every {res['segment_every']} frame(s): {res['total_s']:.1f} s = "
            f"{res['query_fps']:.2f} query frames/s ({stages}); "
            f"peak memory {res['peak_rss_mb'] / 1024:.2f} GB")


if __name__ == "__main__":
    print(json.dumps(_run(json.loads(sys.argv[1]))))
