"""``annotate bench matching``: per-query-frame cost of each matching stage and COLMAP's time
for growing recordings (generated at the given size), to show the growth is about linear."""

from __future__ import annotations

import time
from pathlib import Path

from annotator import ingest
from annotator.geometry import PinholeCamera
from annotator.matching import features, frames, pipeline, retrieval
from annotator.matching.pipeline import MatchedRecordings
from annotator.io.pairs import read_meta
from annotator.synth import generate
from annotator.warps import colmap
from annotator.warps import homography as hg


def main(lengths: list[int], size: list[int], seed: int, work: Path, progress: bool = True) -> list[dict]:
    conf = pipeline.confs["default"]
    rows = []
    for n in lengths:
        synth = generate.make_conf("default", size=size, frames=[n, n], format="frames")
        (pair,) = generate.main(synth, work / f"pairs_{n}", pairs=1, seed=seed, progress=progress)
        meta = read_meta(pair)
        out = work / f"bench_{n}_{time.time_ns()}"  # fresh caches: every stage is timed cold
        fs = {r: ingest.main(conf["ingest"], pair / r, out, name=r, progress=False)
              for r in ("query", "auxiliary", "reference")}
        t = {}
        t0 = time.perf_counter()
        feats = {r: features.main(conf["features"], f, out, progress=False) for r, f in fs.items()}
        t["features (3 recordings)"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        vocab = retrieval.Vocabulary.learn(conf["frames"]["retrieval"], list(feats.values()))
        g = {r: retrieval.global_descriptors(vocab, f) for r, f in feats.items()}
        retrieval.top_k(g["query"], g["auxiliary"], conf["frames"]["retrieval"]["top_k"])
        t["retrieval"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        ms, ver = frames.match_frames(conf["frames"], feats["query"], feats["auxiliary"], g["query"], g["auxiliary"],
                                      fs["query"].size)
        t["verification+alignment"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        for fm in ms:
            vm = ver(fm.query, fm.target)
            hg.global_warp(feats["auxiliary"].keypoints(fm.target), feats["query"].keypoints(fm.query),
                           vm.matches[:, ::-1], fs["query"].size)
        t["homography warps"] = time.perf_counter() - t0
        m = MatchedRecordings(fs, feats, {"auxiliary": ms}, {"auxiliary": ver})
        t0 = time.perf_counter()
        model = colmap.reconstruct(colmap.confs["default"], m, out, PinholeCamera.from_dict(meta["camera"]))
        t["colmap"] = time.perf_counter() - t0
        rows.append({"frames_per_recording": n, "size": list(size),
                     "ms_per_query_frame": {k: round(1000 * v / n, 2) for k, v in t.items()},
                     "colmap_seconds": round(t["colmap"], 1), "colmap": model.reason,
                     "verifications_per_query_frame": round(len(ver.cache) / n, 2)})
    return rows


def table(rows: list[dict]) -> str:
    return "\n".join(f"{row['frames_per_recording']} frames/recording: "
                     + ", ".join(f"{k} {v:.1f} ms/frame" for k, v in row["ms_per_query_frame"].items()) for row in rows)
