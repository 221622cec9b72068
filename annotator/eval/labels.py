"""``annotate eval labels``: ``annotate pair`` on generated pairs, scored against the exact
ground truth.

``oracle`` mode writes, from the ground truth, exactly what a person would: one box prompt per
changed object on the single frame where it is largest (appeared: a query frame; disappeared: an
auxiliary frame). Nothing else of the ground truth reaches the run. Figures: the paper's
frame-wise F1, split into appeared / disappeared; object-level recall (an object is found when
its label overlaps its exact mask with IoU >= 0.5 over the frames where it is visible);
and propagation IoU (the tracks against the exact masks of their recording)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm import tqdm

from annotator import score
from annotator.io.atomic import write_json
from annotator.io.labels import LabelSet
from annotator.io.pairs import read_meta
from annotator.label.prompts import FramePrompt, ObjectPrompt, Prompts, dump
from annotator.metrics import iou
from annotator.synth.groundtruth import instance_map

FOUND_IOU = 0.5


def oracle_prompts(pair: Path, meta: dict) -> Prompts:
    """One box per changed object, on the frame of its recording where it is largest."""
    best: dict[int, tuple[int, int, tuple]] = {}  # id -> (pixels, frame, box)
    kinds = {o["id"]: o["change"] for o in meta["objects"] if o["change"]}
    for rec, kind in (("query", "appeared"), ("auxiliary", "disappeared")):
        for f in range(meta["recordings"][rec]["frames"]):
            ids = instance_map(pair, rec, f)
            for oid in (k for k, v in kinds.items() if v == kind):
                ys, xs = np.nonzero(ids == oid)
                if len(xs) > best.get(oid, (0,))[0]:
                    box = (float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1))
                    best[oid] = (len(xs), f, box)
    objects = [ObjectPrompt(oid, kinds[oid], "query" if kinds[oid] == "appeared" else "auxiliary",
                            (FramePrompt(frame, box),)) for oid, (_, frame, box) in sorted(best.items())]
    return Prompts(objects)


def score_pair(pair: Path, labels_dir: Path, tracks) -> dict:
    """The figures of one labelled generated pair (each frame's instance maps read once)."""
    meta = read_meta(pair)
    kinds = {o["id"]: o["change"] for o in meta["objects"] if o["change"]}
    gt, labels = LabelSet.open(pair / "gt"), LabelSet.open(labels_dir)
    overall = score.main(pair, labels_dir)["overall"]
    ids = {kind: [k for k, v in kinds.items() if v == kind] for kind in ("appeared", "disappeared")}
    f1 = {kind: [] for kind in ids}
    inter, union = dict.fromkeys(kinds, 0), dict.fromkeys(kinds, 0)
    for f in gt.frames:
        truth = gt.instances(f)
        pred = labels.instances(f) if f in labels.frames else np.zeros_like(truth)
        for kind, members in ids.items():  # frame-wise F1 with labels and truth restricted to one kind
            f1[kind].append(score.score_frame(np.isin(truth, members), np.isin(pred, members), f,
                                              score.PAPER_RESOLUTION).f1)
        for oid in kinds:
            inter[oid] += int(((truth == oid) & (pred == oid)).sum())
            union[oid] += int(((truth == oid) | (pred == oid)).sum())
    objects = {oid: inter[oid] / union[oid] if union[oid] else None for oid in kinds}
    found = [v >= FOUND_IOU for v in objects.values() if v is not None]
    propagation = [iou(mask, instance_map(pair, t.recording, f) == t.id) for t in tracks for f, mask in t.masks.items()]
    return {"pair": pair.name, "f1": overall["f1"], "iou": overall["iou"],
            "f1_appeared": float(np.mean(f1["appeared"])), "f1_disappeared": float(np.mean(f1["disappeared"])),
            "object_recall": float(np.mean(found)) if found else None,
            "objects": len(kinds), "object_iou": {str(k): v for k, v in objects.items()},
            "propagation_iou": float(np.mean(propagation)) if propagation else None}


def main(pairs: list[Path], work: Path, mode: str, warp: str, segmenter: str = "bundled",
         progress: bool = True) -> dict:
    from pipelines.pair import pipeline

    rows = []
    for pair in tqdm(pairs, desc="eval labels", disable=not progress):
        meta = read_meta(pair)
        out = Path(work) / pair.name
        prompts_path = out / "prompts.json"
        if mode == "oracle":
            write_json(prompts_path, dump(oracle_prompts(pair, meta)))
        inputs = pipeline.Inputs.for_generated_pair(pair, prompts=prompts_path, segmenter=segmenter, warp=warp)
        result = pipeline.main(pipeline.confs["default"], inputs, out, progress=False)
        rows.append(score_pair(pair, out / "labels", result.tracks))
        rows[-1]["frames_flagged"] = result.summary["frames_flagged"]
    keys = ("f1", "f1_appeared", "f1_disappeared", "object_recall", "propagation_iou")
    overall = {k: float(np.mean([r[k] for r in rows if r[k] is not None])) for k in keys}
    return {"mode": mode, "warp": warp, "pairs": rows, "overall": overall}


def table(result: dict) -> str:
    def fmt(v):
        return "  -  " if v is None else f"{v:.3f}"

    lines = [f"{'pair':12s} {'F1':>6s} {'app.':>6s} {'dis.':>6s} {'recall':>6s} {'prop.':>6s}"]
    for r in result["pairs"] + [dict(result["overall"], pair="overall")]:
        lines.append(f"{r['pair']:12s} {fmt(r['f1']):>6s} {fmt(r['f1_appeared']):>6s} {fmt(r['f1_disappeared']):>6s} "
                     f"{fmt(r['object_recall']):>6s} {fmt(r['propagation_iou']):>6s}")
    return "\n".join(lines)


def write_oracle_prompts(pair: str | Path) -> Path:
    """``pair/prompts.json``: the oracle's prompts (what ``make example`` ships beside the example)."""
    pair = Path(pair)
    write_json(pair / "prompts.json", dump(oracle_prompts(pair, read_meta(pair))))
    return pair / "prompts.json"
