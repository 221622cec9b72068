"""``annotate eval labels``: ``annotate pair`` on generated pairs, scored against the exact
ground truth.

``oracle`` mode writes, from the ground truth, exactly what a person would: one box prompt per
changed object on the single frame where it is largest (appeared: a query frame; disappeared: an
auxiliary frame). Nothing else of the ground truth reaches the run. Figures: the paper's
frame-wise F1, split into appeared / disappeared; object-level recall (an object is found when
its label overlaps its exact mask with IoU >= 0.5 over the frames where it is visible), also over
the objects whose place the reference shows (an appeared object no reference frame looks at cannot be
told from the videos: the proposals reject it, and a person could not call it either);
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
from annotator.synth.groundtruth import instance_map, reference_shows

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
    labelled = {kind: [int(k) for k, o in labels.index.get("objects", {}).items() if o["kind"] == kind]
                for kind in ids}  # the labels' own ids (proposals are numbered apart from the truth)
    f1 = {kind: [] for kind in ids}
    both, area_truth, area_pred = {}, {}, {}  # pixel counts over all frames: (truth id, label id), truth, label
    empty = []
    for f in gt.frames:
        truth = gt.instances(f)
        pred = labels.instances(f) if f in labels.frames else np.zeros_like(truth)
        if f in labels.frames:
            empty.append(not pred.any())
        for kind, members in ids.items():  # frame-wise F1 with labels and truth restricted to one kind
            if members:
                f1[kind].append(score.score_frame(np.isin(truth, members), np.isin(pred, labelled[kind]), f,
                                                  score.PAPER_RESOLUTION).f1)
        codes, counts = np.unique(truth.astype(np.int64) * 256 + pred, return_counts=True)
        for code, n in zip(codes.tolist(), counts.tolist()):
            g, p = divmod(code, 256)
            area_truth[g] = area_truth.get(g, 0) + n
            area_pred[p] = area_pred.get(p, 0) + n
            if g and p:
                both[(g, p)] = both.get((g, p), 0) + n
    pairs_iou = {(g, p): n / (area_truth[g] + area_pred[p] - n) for (g, p), n in both.items() if g in kinds}
    objects, precision = object_match(pairs_iou, {g for g in kinds if g in area_truth}, set(area_pred) - {0})
    found = {g: v >= FOUND_IOU for g, v in objects.items() if v is not None}
    shown = reference_shows(pair, meta)
    found_shown = [ok for g, ok in found.items() if shown[g]]
    propagation = [iou(mask, instance_map(pair, t.recording, f) == t.id) for t in tracks for f, mask in t.masks.items()
                   if t.source == "prompt"]  # a person's prompt carries the object's id (the oracle's)
    return {"pair": pair.name, "f1": overall["f1"], "iou": overall["iou"],
            "f1_appeared": float(np.mean(f1["appeared"])) if ids["appeared"] else None,
            "f1_disappeared": float(np.mean(f1["disappeared"])) if ids["disappeared"] else None,
            "object_recall": float(np.mean(list(found.values()))) if found else None,
            "object_recall_shown": float(np.mean(found_shown)) if found_shown else None,
            "object_precision": float(np.mean(list(precision.values()))) if precision else None,
            "false_alarm_rate": overall["false_alarm_rate"], "empty_frames_share": float(np.mean(empty)),
            "objects": len(kinds), "labelled_objects": len(precision),
            "not_in_reference_view": sorted(g for g in found if not shown[g]),
            "object_iou": {str(k): v for k, v in objects.items()},
            "missed": [k for k, v in objects.items() if v is None or v < FOUND_IOU],
            "false_objects": [k for k, ok in precision.items() if not ok],
            "propagation_iou": float(np.mean(propagation)) if propagation else None}


def object_match(pairs_iou: dict, visible: set[int], labelled: set[int]) -> tuple[dict, dict]:
    """Per exact object seen in the query its best IoU with one labelled object (0 when none touches it),
    and per labelled object whether it is some exact object (IoU >= FOUND_IOU): recall and precision at
    the object level, whatever ids the labels use."""
    best = {g: max((v for (gg, _), v in pairs_iou.items() if gg == g), default=0.0) for g in sorted(visible)}
    precision = {p: any(v >= FOUND_IOU for (_, pp), v in pairs_iou.items() if pp == p) for p in sorted(labelled)}
    return best, precision


MODES = ("oracle", "auto", "auto+fix")


def _fixes(oracle: Prompts, row: dict) -> Prompts:
    """What a reviewer adds to an automatic run: one oracle box for each object it missed, and the removal of
    each object it invented."""
    boxes = {o.id: o for o in oracle.objects}
    return Prompts([boxes[g] for g in row["missed"] if g in boxes], remove=set(row["false_objects"]))


def main(pairs: list[Path], work: Path, mode: str, warp: str, segmenter: str = "bundled",
         progress: bool = True, proposals_model: str = "bundled") -> dict:
    """``annotate pair`` on every pair in ``mode``: ``oracle`` (one box per changed object, no proposals),
    ``auto`` (proposals only) or ``auto+fix`` (the automatic run, then the reviewer's fixes on top)."""
    from pipelines.pair import pipeline

    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}")
    rows = []
    for pair in tqdm(pairs, desc="eval labels", disable=not progress):
        meta = read_meta(pair)
        out = Path(work) / pair.name
        prompts_path = out / "prompts.json"
        oracle = oracle_prompts(pair, meta)  # reads every instance map of two recordings: once a pair
        prompts = oracle if mode == "oracle" else Prompts()
        write_json(prompts_path, dump(prompts))
        inputs = pipeline.Inputs.for_generated_pair(pair, prompts=prompts_path, segmenter=segmenter,
                                                    proposals=mode != "oracle")
        conf = pipeline.make_conf("default", warp, proposals_model=proposals_model)
        result = pipeline.main(conf, inputs, out, progress=False)
        row = score_pair(pair, out / "labels", result.tracks)
        row["prompts"] = len(prompts.objects)
        if mode == "auto+fix":
            fixes = _fixes(oracle, row)
            write_json(prompts_path, dump(fixes))
            result = pipeline.main(conf, inputs, out, progress=False)
            before = {k: row[k] for k in ("f1", "object_recall", "object_precision")}
            row = score_pair(pair, out / "labels", result.tracks)
            row.update(prompts=len(fixes.objects) + len(fixes.remove), boxes_added=len(fixes.objects),
                       removed=len(fixes.remove), before_fixes=before)
        row["oracle_prompts"] = len(oracle.objects)
        row["frames_flagged"] = result.summary["frames_flagged"]
        row["proposals"] = result.summary["proposals"]
        rows.append(row)
    keys = ("f1", "f1_appeared", "f1_disappeared", "object_recall", "object_recall_shown", "object_precision",
            "false_alarm_rate", "empty_frames_share", "propagation_iou", "prompts", "oracle_prompts")
    overall = {k: _mean([r[k] for r in rows]) for k in keys}
    return {"mode": mode, "warp": warp, "pairs": rows, "overall": overall}


def _mean(values: list) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def table(result: dict) -> str:
    def fmt(v):
        return "  -  " if v is None else f"{v:.3f}" if isinstance(v, float) else str(v)

    cols = (("F1", "f1"), ("app.", "f1_appeared"), ("dis.", "f1_disappeared"), ("recall", "object_recall"),
            ("shown", "object_recall_shown"), ("prec.", "object_precision"), ("FA", "false_alarm_rate"),
            ("empty", "empty_frames_share"), ("prop.", "propagation_iou"), ("prompts", "prompts"))
    lines = [f"{'pair':12s} " + " ".join(f"{c:>7s}" for c, _ in cols)]
    for r in result["pairs"] + [dict(result["overall"], pair="overall")]:
        lines.append(f"{r['pair']:12s} " + " ".join(f"{fmt(r[k]):>7s}" for _, k in cols))
    if result["mode"] != "oracle":
        o = result["overall"]
        lines.append(f"mode {result['mode']}: {fmt(o['prompts'])} prompts per pair against {fmt(o['oracle_prompts'])} "
                     "for the oracle (one box per changed object)")
    return "\n".join(lines)


def write_oracle_prompts(pair: str | Path) -> Path:
    """``pair/prompts.json``: the oracle's prompts (what ``make example`` ships beside the example)."""
    pair = Path(pair)
    write_json(pair / "prompts.json", dump(oracle_prompts(pair, read_meta(pair))))
    return pair / "prompts.json"
