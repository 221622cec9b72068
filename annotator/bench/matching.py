"""``annotate bench matching``: per-query-frame cost of each matching stage and COLMAP's time
for growing recordings (generated at the given size), to show the growth is about linear."""

from __future__ import annotations

import time
from pathlib import Path

from annotator import ingest
from annotator.geometry import PinholeCamera
from annotator.io.pairs import read_meta
from annotator.matching import chain, features, matches, retrieval
from annotator.synth import generate
from annotator.reconstruction import reconstruct
from annotator.warps import homography as hg


def main(lengths: list[int], size: list[int], seed: int, work: Path, progress: bool = True) -> list[dict]:
    conf = chain.confs["default"]
    rows = []
    for n in lengths:
        synth = generate.make_conf("default", size=size, frames=[n, n], format="frames")
        (pair,) = generate.main(synth, work / f"pairs_{n}", pairs=1, seed=seed, progress=progress)
        meta = read_meta(pair)
        out = work / f"bench_{n}_{time.time_ns()}"  # fresh caches: every stage is timed cold
        frame_sets = {r: ingest.main(conf["ingest"], pair / r, out, name=r, progress=False)
                      for r in ("query", "auxiliary", "reference")}
        seconds = {}
        t0 = time.perf_counter()
        feats = {r: features.main(conf["features"], f, out, progress=False) for r, f in frame_sets.items()}
        seconds["features (3 recordings)"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        index = retrieval.main(conf["matches"]["retrieval"], feats, out)
        seconds["retrieval"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        found, verifier = matches.main(conf["matches"], feats["query"], feats["auxiliary"], index, "auxiliary",
                                       frame_sets["query"].size, out)
        seconds["verification+alignment"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        for frame_match in found:
            verified = verifier(frame_match.query, frame_match.target)
            hg.global_warp(feats["auxiliary"].keypoints(frame_match.target),
                           feats["query"].keypoints(frame_match.query),
                           verified.matches[:, ::-1], frame_sets["query"].size)
        seconds["homography warps"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        model = reconstruct.main(reconstruct.confs["default"], reconstruct.Inputs(frame_sets, feats, index), out,
                                   PinholeCamera.from_dict(meta["camera"]))
        seconds["colmap"] = time.perf_counter() - t0
        rows.append({"frames_per_recording": n, "size": list(size),
                     "ms_per_query_frame": {k: round(1000 * v / n, 2) for k, v in seconds.items()},
                     "colmap_seconds": round(seconds["colmap"], 1), "colmap": model.reason,
                     "verifications_per_query_frame": round(len(verifier.cache) / n, 2)})
    return rows


def table(rows: list[dict]) -> str:
    return "\n".join(f"{row['frames_per_recording']} frames/recording: "
                     + ", ".join(f"{k} {v:.1f} ms/frame" for k, v in row["ms_per_query_frame"].items()) for row in rows)
