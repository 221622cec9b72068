"""Warp-and-segment labels for a generated pair, with exact object masks standing in for the
segmenter: the paper's labelling procedure (appendix "Warp-and-segment label generation") run on
our matching and warps, so its labels can be scored against the exact ground truth — the ceiling
our matching and warps allow.

    python -m pipelines.synthetic.pipeline --pair examples/pair_0000 --out work/

The same job as ``annotate pair`` (``pipelines/pair``), with the ground-truth mask source:
appeared objects from the query, disappeared ones from the auxiliary recording, warped into each
query frame from several matched frames (``auto``) and kept where the warps agree.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from annotator import score
from annotator.io.pairs import read_meta
from annotator.label.tracks import GroundTruthSource
from pipelines.pair import pipeline as pair_job


def main(pair: Path, out: Path) -> dict:
    inputs = pair_job.Inputs.for_generated_pair(pair, source=GroundTruthSource(pair, read_meta(pair)))
    result = pair_job.main(pair_job.confs["default"], inputs, out, progress=False)
    overall = score.main(pair, out / "labels")["overall"]
    return {"f1": overall["f1"], "iou": overall["iou"], "frames_flagged": result.summary["frames_flagged"]}


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pair", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    print(json.dumps(main(args.pair, args.out)))
