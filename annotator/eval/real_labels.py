"""The labels on real room revisits with masks: ``annotate eval labels --real DIR``.

``DIR/obchange_masks/objects.json`` masks the objects that appeared between two visits of a room on some frames
of the later visit (``DIR/obchange/<room>/<scene>/``). Per room the tool labels the later visit as query with the
earlier one as reference and auxiliary (nothing disappeared is masked, so the auxiliary adds only its views), in
``mode`` ``auto`` (no prompts: the proposals) or ``oracle`` (one box per masked object, from objects.json). The
masked frames are scored as ``annotate score`` scores a frame (the paper's frame-wise F1 at 1024²) against the
union of their masks, and the objects as ``eval labels`` counts them: a masked object is found where one labelled
object covers it with IoU >= 0.5, a labelled object on a masked frame is right where it is one of the masks.
A frame holds only the masked objects: another change there would count against precision.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from annotator import score
from annotator.errors import InputError
from annotator.eval.labels import FOUND_IOU, object_match
from annotator.io.atomic import write_json
from annotator.io.labels import LabelSet
from annotator.label.prompts import FramePrompt, ObjectPrompt, Prompts, dump

MODES = ("auto", "oracle")


def masked_visits(real: Path) -> dict[tuple[str, str], list[dict]]:
    """(room, scene) -> its masked objects (objects.json's entries, each with its frame number and mask)."""
    index = Path(real) / "obchange_masks" / "objects.json"
    try:
        objects = json.loads(index.read_text())["objects"]
    except (OSError, ValueError, KeyError) as e:
        raise InputError(f"{index}: not the masks' index ({e}); pass the real data folder holding "
                         "obchange_masks/ and obchange/") from None
    visits: dict[tuple[str, str], list[dict]] = {}
    for o in objects:
        frame = int(re.search(r"(\d+)", o["frame"]).group(1))
        mask = cv2.imread(str(index.parent / o["mask"]), cv2.IMREAD_GRAYSCALE)
        if mask is None:
            raise InputError(f"{index.parent / o['mask']}: missing or unreadable mask")
        visits.setdefault((o["room"], o["scene"]), []).append(dict(o, frame_number=frame, pixels=mask > 127))
    return visits


def _earlier(real: Path, room: str, scene: str) -> Path:
    """The visit before ``scene`` (scene2 -> scene1): the reference the masks' objects appeared against."""
    k = int(re.search(r"(\d+)", scene).group(1))
    return Path(real) / "obchange" / room / f"scene{k - 1}"


def oracle_prompts(objects: list[dict]) -> Prompts:
    return Prompts([ObjectPrompt(k + 1, "appeared", "query", (FramePrompt(o["frame_number"], tuple(o["box_xyxy"])),),
                                 label=o["object"]) for k, o in enumerate(objects)])


def score_visit(objects: list[dict], labels_dir: Path) -> dict:
    """The masked frames' F1 and the objects' recall and precision (see the module's docstring)."""
    labels = LabelSet.open(labels_dir)
    frames = sorted({o["frame_number"] for o in objects})
    f1, both, area_truth, area_pred = [], {}, {}, {}
    for f in frames:
        shape = objects[0]["pixels"].shape
        truth = np.zeros(shape, np.int64)
        for k, o in enumerate(objects):
            if o["frame_number"] == f:
                truth[o["pixels"]] = k + 1
        pred = labels.instances(f).astype(np.int64) if f in labels.frames else np.zeros(shape, np.int64)
        if pred.shape != shape:
            pred = cv2.resize(pred.astype(np.uint8), shape[::-1], interpolation=cv2.INTER_NEAREST).astype(np.int64)
        f1.append(score.score_frame(truth > 0, pred > 0, f, score.PAPER_RESOLUTION).f1)
        codes, counts = np.unique(truth * 256 + pred, return_counts=True)
        for code, n in zip(codes.tolist(), counts.tolist()):
            g, p = divmod(code, 256)
            area_truth[g] = area_truth.get(g, 0) + n
            area_pred[(f, p)] = area_pred.get((f, p), 0) + n
            if g and p:
                both[(g, (f, p))] = both.get((g, (f, p)), 0) + n
    pairs_iou = {(g, p): n / (area_truth[g] + area_pred[p] - n) for (g, p), n in both.items()}
    found, right = object_match(pairs_iou, set(range(1, len(objects) + 1)), {p for p in area_pred if p[1]})
    return {"f1": float(np.mean(f1)), "frames": len(frames), "objects": len(objects),
            "object_recall": float(np.mean([v >= FOUND_IOU for v in found.values()])),
            "object_precision": float(np.mean(list(right.values()))) if right else None,
            "labelled_objects": len(right),
            "missed": [objects[g - 1]["object"] for g, v in found.items() if v < FOUND_IOU],
            "object_iou": {objects[g - 1]["object"]: round(v, 3) for g, v in found.items()}}


def main(real: Path, work: Path, mode: str = "auto", warp: str = "auto", progress: bool = True,
         segmenter: str = "bundled", proposals_model: str = "bundled") -> dict:
    from pipelines.pair import pipeline

    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}")
    rows = []
    for (room, scene), objects in tqdm(sorted(masked_visits(real).items()), desc="eval labels --real",
                                       disable=not progress):
        query, earlier = Path(real) / "obchange" / room / scene, _earlier(real, room, scene)
        for folder in (query, earlier):
            if not folder.is_dir():
                raise InputError(f"{folder}: no such visit; pass the real data folder holding obchange/")
        out = Path(work) / f"{room}_{scene}"
        prompts_path = out / "prompts.json"
        write_json(prompts_path, dump(oracle_prompts(objects) if mode == "oracle" else Prompts()))
        inputs = pipeline.Inputs(query, earlier, earlier, prompts_path, segmenter, proposals=mode == "auto")
        result = pipeline.main(pipeline.make_conf("default", warp, proposals_model=proposals_model), inputs, out,
                               progress=False)
        row = {"visit": f"{room} {earlier.name} -> {scene}", **score_visit(objects, out / "labels"),
               "proposals": result.summary["proposals"]}
        rows.append(row)
    labelled = sum(r["labelled_objects"] for r in rows)
    right = sum(r["object_precision"] * r["labelled_objects"] for r in rows if r["labelled_objects"])
    overall = {"f1": float(np.mean([r["f1"] for r in rows])),  # the masked frames' mean, each visit alike
               "object_recall": sum(r["object_recall"] * r["objects"] for r in rows) / sum(r["objects"] for r in rows),
               "object_precision": right / labelled if labelled else None,  # over all objects, pooled
               "objects": sum(r["objects"] for r in rows), "labelled_objects": labelled}
    return {"mode": mode, "warp": warp, "visits": rows, "overall": overall}


def no_change(sets: Path, work: Path, warp: str = "auto", progress: bool = True,
              segmenter: str = "bundled", proposals_model: str = "bundled") -> dict:
    """Real no-change photo sets (``sets/<scene>/*.jpg``: one scene photographed from nearby views, nothing
    moved): per set the even-numbered photos as query and the odd ones as reference and auxiliary, no prompts;
    every query frame labelled with change is a false alarm."""
    import shutil

    from pipelines.pair import pipeline

    scenes = sorted(d for d in Path(sets).iterdir() if d.is_dir())
    if not scenes:
        raise InputError(f"{sets}: no photo sets (folders of photos) here; pass e.g. ../shared/data/real_train/"
                         "hope_nochange")
    rows = []
    for scene in tqdm(scenes, desc="eval labels --no-change", disable=not progress):
        photos = sorted(f for f in scene.iterdir() if f.suffix.lower() in (".jpg", ".jpeg", ".png"))
        out = Path(work) / scene.name
        parts = {}
        for role, chosen in (("query", photos[0::2]), ("earlier", photos[1::2])):
            parts[role] = out / "photos" / role
            parts[role].mkdir(parents=True, exist_ok=True)
            for f in chosen:
                if not (parts[role] / f.name).exists():
                    shutil.copyfile(f, parts[role] / f.name)
        inputs = pipeline.Inputs(parts["query"], parts["earlier"], parts["earlier"], segmenter=segmenter)
        result = pipeline.main(pipeline.make_conf("default", warp, proposals_model=proposals_model), inputs,
                               out / "run", progress=False)
        rows.append({"scene": scene.name, "frames": result.summary["frames"],
                     "frames_with_change": result.summary["frames_with_change"],
                     "objects": result.summary["objects"], "proposals": result.summary["proposals"]})
    frames = sum(r["frames"] for r in rows)
    marked = sum(r["frames_with_change"] for r in rows)
    return {"sets": rows, "overall": {"frames": frames, "frames_with_change": marked,
                                      "share_with_change": marked / frames if frames else None}}


def table(result: dict) -> str:
    lines = [f"{'visit':28s} {'F1':>6s} {'recall':>7s} {'prec.':>6s}  missed"]
    for r in result["visits"]:
        prec = "  -  " if r["object_precision"] is None else f"{r['object_precision']:.3f}"
        lines.append(f"{r['visit']:28s} {r['f1']:6.3f} {r['object_recall']:7.3f} {prec:>6s}  "
                     f"{', '.join(r['missed']) or '-'}")
    o = result["overall"]
    prec = "  -  " if o["object_precision"] is None else f"{o['object_precision']:.3f}"
    lines.append(f"{'overall (' + str(o['objects']) + ' objects)':28s} {o['f1']:6.3f} {o['object_recall']:7.3f} "
                 f"{prec:>6s}")
    return "\n".join(lines)
