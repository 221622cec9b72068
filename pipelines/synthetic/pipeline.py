"""Warp-and-segment labels for a generated pair, with exact object masks standing in for the
segmenter: the paper's labelling procedure (appendix "Warp-and-segment label generation") run on
our matching and warps, so its labels can be scored against the exact ground truth.

    python -m pipelines.synthetic.pipeline --pair examples/pair_0000 --out work/

Appeared objects are taken from the query (as segmenting the query would); disappeared objects
are taken from the matched auxiliary frames and warped into each query frame with ``auto``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from annotator import score
from annotator.geometry import PinholeCamera
from annotator.io.labels import LabelWriter
from annotator.matching import chain
from annotator.synth.groundtruth import instance_map
from annotator.io.pairs import read_meta
from annotator.warps import auto, colmap

MIN_PIXELS = 100



def main(pair: Path, out: Path) -> dict:
    meta = read_meta(pair)
    recs = {r: pair / meta["recordings"][r]["path"] for r in ("query", "auxiliary")}
    matched = chain.main(chain.confs["default"], recs, out / "work", targets=("auxiliary",), progress=False)
    model = colmap.reconstruct(colmap.confs["default"], matched, out / "work", PinholeCamera.from_dict(meta["camera"]))
    kinds = {o["id"]: o["change"] for o in meta["objects"] if o["change"]}
    aux_maps = [instance_map(pair, "auxiliary", j) for j in range(len(matched.frames["auxiliary"]))]
    feats_a = matched.features["auxiliary"]
    views = {oid: [("auxiliary", j, feats_a.keypoints(j), mp == oid) for j, mp in enumerate(aux_maps)
                   if model.registered("auxiliary", j) and (mp == oid).sum() >= MIN_PIXELS]
             for oid, k in kinds.items() if k == "disappeared"}
    size = matched.frames["query"].size
    writer = LabelWriter(out / "labels", size, {i: {"kind": k} for i, k in kinds.items()},
                         source="warp-and-segment with exact masks (pipelines/synthetic)")
    reasons: dict[str, int] = {}
    for frame_match in matched.matches["auxiliary"]:
        query_ids = instance_map(pair, "query", frame_match.query)
        ids = np.where(np.isin(query_ids, [i for i, k in kinds.items() if k == "appeared"]), query_ids, 0)
        for oid in views:
            src = next((j for j in frame_match.neighbourhood if (aux_maps[j] == oid).sum() >= MIN_PIXELS), None)
            if frame_match.flagged or src is None:
                continue
            verified = matched.verifiers["auxiliary"](frame_match.query, src)
            w = auto.object_warps(colmap.confs["default"], feats_a.keypoints(src),
                                  matched.features["query"].keypoints(frame_match.query),
                                  verified.matches[:, ::-1], src, aux_maps[src] == oid, frame_match.query, size, model,
                                  "auxiliary", views[oid])["auto"]
            reasons[w.reason.split(":")[0]] = reasons.get(w.reason.split(":")[0], 0) + 1
            if w.mask is not None:
                ids[w.mask & (ids == 0)] = oid
        writer.add(frame_match.query, ids)
    writer.close()
    result = score.main(pair, out / "labels")
    return {"f1": result["overall"]["f1"], "iou": result["overall"]["iou"], "warps_used": reasons}


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pair", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    print(json.dumps(main(args.pair, args.out)))
