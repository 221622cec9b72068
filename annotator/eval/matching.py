"""``annotate eval matching``: frame matching and warps against a generated pair's exact truth.

* match_accuracy: share of query frames whose match lies in the ground truth's best-overlap
  neighbourhood (``groundtruth``), for the auxiliary and the reference recording;
* warp_iou: changed-object masks of the matched target frame (exact, from its instance map)
  warped into the query frame, IoU against the query's exact mask of that object in the
  all-objects state; median and 10th percentile per mode, split planar (flat items) /
  non-planar (boxes, prisms)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm import tqdm

from annotator.geometry import PinholeCamera
from annotator.matching import chain
from annotator.synth import groundtruth
from annotator.synth.groundtruth import instance_map
from annotator.metrics import iou
from annotator.io.pairs import read_meta
from annotator.reconstruction import reconstruct
from annotator.warps import auto, colmap

MODES = ("homography-global", "homography-local", "colmap-plane", "colmap-hull", "auto")

MIN_PIXELS = 100



def evaluate_pair(pair: Path, work: Path, progress: bool = False) -> dict:
    meta = read_meta(pair)
    recs = {r: pair / meta["recordings"][r]["path"] for r in ("query", "auxiliary", "reference")}
    conf = chain.confs["default"]
    if meta["size"][0] > conf["ingest"]["max_side"]:
        raise ValueError("evaluation needs working frames at the generated resolution")
    matched = chain.main(conf, recs, work, progress=progress)
    shape = {o["id"]: o["shape"] for o in meta["objects"]}
    # objects each target holds: the auxiliary all changed ones, the reference the disappeared ones
    warpable = {"auxiliary": [o["id"] for o in meta["objects"] if o["change"]],
                "reference": [o["id"] for o in meta["objects"] if o["change"] == "disappeared"]}
    size = matched.frames["query"].size
    model = reconstruct.main(reconstruct.confs["default"], matched, work, PinholeCamera.from_dict(meta["camera"]))
    out = {"match": {}, "warp": {}, "colmap": {"ok": model.ok, "reason": model.reason,
                                             "registered": {r: len(model.poses.get(r, {})) for r in recs}}}
    inst = {r: [instance_map(pair, r, j) for j in range(len(matched.frames[r]))] for r in ("auxiliary", "reference")}
    for target, matches in matched.matches.items():
        nbh = groundtruth.neighbourhoods(groundtruth.overlap_matrix(pair, "query", target))
        out["match"][target] = {"correct": [frame_match.target in n for frame_match, n in zip(matches, nbh)],
                                "flagged": [frame_match.flagged for frame_match in matches]}
        inst_t = inst[target]
        kps_t = matched.features[target]
        ious = {mode: {"planar": [], "non_planar": []} for mode in MODES}
        hull_of: dict[int, tuple] = {}
        for frame_match in matches:
            if frame_match.flagged:
                continue
            gt_q = instance_map(pair, "query_auxiliary_state", frame_match.query)
            for oid in warpable[target]:
                q_mask = gt_q == oid
                if q_mask.sum() < MIN_PIXELS:
                    continue
                src = next((j for j in frame_match.neighbourhood if (inst_t[j] == oid).sum() >= MIN_PIXELS), None)
                if src is None:
                    continue
                if oid not in hull_of:  # carved from its masks in the recordings (not the query) that hold it
                    hull_of[oid] = colmap.carve_hull(colmap.confs["default"], model, [
                        (r, j, matched.features[r].keypoints(j), maps[j] == oid) for r, maps in inst.items()
                        for j in range(len(maps)) if model.registered(r, j) and (maps[j] == oid).sum() >= MIN_PIXELS])
                verified = matched.verifiers[target](frame_match.query, src)
                warps = auto.object_warps(colmap.confs["default"], kps_t.keypoints(src),
                                          matched.features["query"].keypoints(frame_match.query),
                                          verified.matches[:, ::-1], src, inst_t[src] == oid, frame_match.query, size,
                                          model, target, hull_of[oid])
                kind = "planar" if shape[oid] == "flat" else "non_planar"
                for mode, w in warps.items():
                    ious[mode][kind].append(iou(w.mask, q_mask) if w.mask is not None else 0.0)
        out["warp"][target] = ious
    return out


def _stats(values: list[float]) -> dict:
    if not values:
        return {"n": 0}
    v = np.array(values)
    return {"n": len(v), "median": round(float(np.median(v)), 4), "p10": round(float(np.percentile(v, 10)), 4)}


def summarise(results: list[dict]) -> dict:
    summary = {"match_accuracy": {}, "flagged": {}, "warp_iou": {},
               "colmap": [r["colmap"] for r in results]}
    for target in results[0]["match"]:
        correct = sum((r["match"][target]["correct"] for r in results), [])
        flagged = sum((r["match"][target]["flagged"] for r in results), [])
        summary["match_accuracy"][target] = round(float(np.mean(correct)), 4)
        summary["flagged"][target] = round(float(np.mean(flagged)), 4)
        summary["warp_iou"][target] = {
            mode: {kind: _stats(sum((r["warp"][target][mode][kind] for r in results), []))
                   for kind in ("planar", "non_planar")}
            for mode in results[0]["warp"][target]}
    return summary


def main(pairs: list[Path], work: Path, progress: bool = True) -> dict:
    results = [evaluate_pair(p, work / p.name) for p in tqdm(pairs, desc="evaluate matching", disable=not progress)]
    return {"pairs": len(pairs), **summarise(results)}


def table(result: dict) -> str:
    lines = []
    for target, acc in result["match_accuracy"].items():
        lines.append(f"query -> {target}: match accuracy {acc:.3f} (flagged {result['flagged'][target]:.1%})")
        for mode, kinds in result["warp_iou"][target].items():
            cells = [f"{k} n={v['n']}" + (f" median {v['median']:.3f} p10 {v['p10']:.3f}" if v["n"] else "")
                     for k, v in kinds.items()]
            lines.append(f"  {mode:18s} " + " | ".join(cells))
    return "\n".join(lines)
