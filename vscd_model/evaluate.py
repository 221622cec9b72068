"""``annotate eval model``: VSCDNet, its ablations and the image-based baseline on held-out
generated test pairs, in one harness, scored by ``annotate score`` (the paper's frame-wise F1).

Every method sees the same keyframes (the paper's rule, 32 per video). Ablations switch modules
off at inference on the same weights (they are not retrained). The baseline's threshold and
minimum region size are tuned on the validation split of the same preset, on the grid the
model's own calibration used.
"""

from __future__ import annotations

import itertools
import json
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from annotator import score
from annotator.errors import InputError
from annotator.io.atomic import write_image, write_json
from annotator.io.labels import LabelSet, frame_name
from annotator.io.recording import open_recording
from annotator.synth import generate, splits
from vscd_model import data
from vscd_model.baseline import ImageDifferenceBaseline
from vscd_model.build import CARD, load_model, mask_settings, model_dir
from vscd_model.modeling.vscdnet import Switches
from vscd_model.postprocess import MIN_AREAS, best_setting, binarize, frame_f1
from vscd_model.predict import read_keyframes
from vscd_model.predictor import VSCDPredictor

ABLATIONS = {
    "VSCDNet": Switches(),
    "top-1 reference only": Switches(top1_only=True),
    "no C_f": Switches(frame_confidence=False),
    "no C_sp": Switches(patch_confidence=False),
    "no alignment token": Switches(alignment_token=False),
}
BASELINE = "image baseline (top-1 + homography + difference)"
BASELINE_THRESHOLDS = (0.6, 0.8, 1.0, 1.25, 1.5, 2.0, 2.5, 3.0)  # on its difference score (about 1 = change)


def check_held_out(model: str | Path, seed: int, pairs: int = 1) -> None:
    """Refuse test pairs of the model's training and validation splits."""
    card = model_dir(model) / CARD
    if card.is_file():
        splits.check_held_out(splits.PairSet("the test pairs", seed, pairs), json.loads(card.read_text()))


def _write_masks(root: Path, frames: list[int], masks) -> None:
    for f, m in zip(frames, masks):
        write_image(root / "masks" / f"{frame_name(f)}.png", m.astype(np.uint8) * 255)


def tune_baseline(pairs: list[Path], keyframes: int, work: Path, progress: bool = True) -> dict:
    """The baseline threshold and minimum region size with the best mean frame-wise F1 on
    validation pairs (the grid the model's calibration uses; cached)."""
    cache = work / "baseline_calibration.json"
    if cache.is_file():
        return json.loads(cache.read_text())
    base = ImageDifferenceBaseline()
    runs = []  # per pair: (score maps, label masks) of its query keyframes
    for pair in tqdm(pairs, desc="tune baseline", disable=not progress):
        labels = LabelSet.open(pair / "gt")
        _, rf = read_keyframes(pair / "reference.mp4", keyframes)
        qi, qf = read_keyframes(pair / "query.mp4", keyframes, labels.frames)
        runs.append(([fr.score for fr in base.predict(rf, qf)], [labels.mask(q) for q in qi]))

    def f1(threshold, min_area):
        return float(np.mean([np.mean([frame_f1(base.threshold(s, threshold, min_area), m) for s, m in zip(*run)])
                              for run in runs]))

    (t, a), best, _ = best_setting(f1, BASELINE_THRESHOLDS, MIN_AREAS)
    result = {"threshold": t, "min_area": a, "val_f1": best, "val_pairs": [str(p) for p in pairs]}
    write_json(cache, result)
    return result


def main(model: str | Path, preset: str, seed: int, pairs: int, work: Path, cache: Path, keyframes: int = 32,
         progress: bool = True, precision: str = "auto", real: Path | None = None, viewpoint: float = 0.0) -> dict:
    """``preset`` backdrop: the test pairs on the held-out part of the real sweep ``real/redkitchen`` with
    held-out photos' objects (``annotator.synth.backdrop``; ``viewpoint`` > 0 draws their references from
    other directions), the baseline tuned on validation pairs of its training part."""
    net, info = load_model(model)  # a wrong --model is reported before any generating
    check_held_out(model, seed, pairs)
    if preset == "backdrop":
        if real is None:
            raise InputError("--preset backdrop draws on the real sweep: give --real-train DIR "
                             "(e.g. ../shared/data/real_train)")
        conf = data.backdrop_conf(real, "test", viewpoint=viewpoint)
    else:
        conf = generate.make_conf(preset)
    name = f"{preset}-{seed}" if not viewpoint else f"{preset}-viewpoint{viewpoint:g}-{seed}"
    test = generate.main(conf, work / "pairs" / name, pairs=pairs, seed=seed, progress=progress)
    val = data.generate_split(f"val-{preset}", 2 if preset == "hard" else 4, cache, progress=progress, real=real)
    tuned = tune_baseline(val, keyframes, work / f"val-{preset}", progress)
    pred_root = work / "pred" / name
    threshold, min_area = mask_settings(info)
    predictor = VSCDPredictor(net, precision=precision)
    base = ImageDifferenceBaseline({"threshold": tuned["threshold"], "min_area": tuned["min_area"]})
    names = {name: f"m{i}" for i, name in enumerate([*ABLATIONS, BASELINE])}
    for pair in tqdm(test, desc=f"eval {preset}", disable=not progress):
        labels = LabelSet.open(pair / "gt")
        _, rf = read_keyframes(pair / "reference.mp4", keyframes)  # decoded once for every method
        qi, qf = read_keyframes(pair / "query.mp4", keyframes, labels.frames)
        for name, switches in ABLATIONS.items():
            net.switches = switches
            probs = predictor.predict(rf, qf).probs
            _write_masks(pred_root / names[name] / pair.name, qi, [binarize(p, threshold, min_area) for p in probs])
        _write_masks(pred_root / names[BASELINE] / pair.name, qi, [f.mask for f in base.predict(rf, qf)])
    net.switches = Switches()
    pairs_root = test[0].parent
    methods = {}
    for name, key in names.items():
        res = score.main(pairs_root, pred_root / key)
        methods[name] = dict(res["overall"], per_pair_f1=[round(r["f1"], 4) for r in res["pairs"]],
                             strata=res["strata"])
    best_base = methods[BASELINE]["f1"]
    return {"preset": preset, "seed": seed, "pairs": len(test), "keyframes": keyframes, "model": str(model),
            **({"viewpoint": viewpoint} if viewpoint else {}),
            "precision": predictor.precision,
            "model_calibration": {"threshold": threshold, "min_area": min_area},
            "baseline_calibration": {"threshold": tuned["threshold"], "min_area": tuned["min_area"]},
            "methods": methods, "best_baseline": BASELINE,
            "f1_ratio_to_best_baseline": methods["VSCDNet"]["f1"] / max(best_base, 1e-9)}


def table(result: dict) -> str:
    lines = [f"{result['pairs']} test pairs ({result['preset']}, seed {result['seed']}), "
             f"{result['keyframes']} keyframes",
             f"{'method':52s} {'F1':>6s} {'IoU':>6s} {'prec':>6s} {'rec':>6s} {'FA':>6s}"]
    fmt = lambda v: f"{v:6.3f}" if v is not None else "     -"  # noqa: E731
    for name, m in result["methods"].items():
        lines.append(f"{name:52s} {fmt(m['f1'])} {fmt(m['iou'])} {fmt(m['precision'])} {fmt(m['recall'])} "
                     f"{fmt(m['false_alarm_rate'])}")
    lines.append(f"VSCDNet / best baseline F1: {result['f1_ratio_to_best_baseline']:.2f}x")
    return "\n".join(lines)


def evaluate_real(model: str | Path, masks_dir: Path, images_root: Path, overlays: Path | None = None,
                  precision: str = "auto") -> dict:
    """The dev protocol on real revisits (``../shared/data/real``): the query is the whole sweep of
    the masked frame's visit (as a query video's keyframes), the reference the room's scene1 sweep,
    and every frame with masked changes (``obchange_masks/objects.json``: the union of its objects
    is the truth) is scored twice — **same-view** (every scene1 frame, one of them taken from the
    query frame's own viewpoint) and **cross-view** (scene1 without the frame of the query frame's
    index, so it must be matched to a neighbouring viewpoint, as along a different path).
    Frame-wise F1 per frame and setting, and the share of the frame marked outside the truth. Each sweep
    is read once, and the same-view prediction made once per visit (it serves all its masked frames)."""
    objects_json = Path(masks_dir) / "objects.json"
    if not objects_json.is_file():
        raise InputError(f"{masks_dir}: no objects.json; pass the obchange_masks folder of the real data")
    net, info = load_model(model)
    threshold, min_area = mask_settings(info)
    predictor = VSCDPredictor(net, precision=precision)
    truth: dict[tuple[str, str, str], np.ndarray] = {}
    for obj in json.loads(objects_json.read_text())["objects"]:
        mask = cv2.imread(str(Path(masks_dir) / obj["mask"]), cv2.IMREAD_GRAYSCALE)
        if mask is None:
            raise InputError(f"{Path(masks_dir) / obj['mask']}: missing or unreadable mask")
        key = (obj["room"], obj["scene"], obj["frame"])
        truth[key] = truth.get(key, np.zeros(mask.shape, bool)) | (mask > 127)

    @lru_cache(maxsize=None)
    def sweep(room: str, scene: str) -> tuple[list[str], list[np.ndarray]]:
        folder = Path(images_root) / room / scene
        if not folder.is_dir():
            raise InputError(f"{folder}: missing; pass --real-images, the obchange folder of the real data")
        rec = open_recording(folder)
        return [p.name for p in rec.files], [f for _, f in rec.frames(list(range(rec.num_frames)))]

    @lru_cache(maxsize=None)
    def prediction(room: str, scene: str, without: str | None):
        """The visit's sweep predicted against scene1 (less the frame named ``without``)."""
        names, ref = sweep(room, "scene1")
        return predictor.predict([f for n, f in zip(names, ref) if n != without], sweep(room, scene)[1])

    rows = []
    for (room, scene, frame), gt in sorted(truth.items()):
        ref_names, query_names = sweep(room, "scene1")[0], sweep(room, scene)[0]
        if frame not in query_names:
            raise InputError(f"{Path(images_root) / room / scene / frame}: missing; pass --real-images, the "
                             "obchange folder of the real data")
        i = query_names.index(frame)
        query = sweep(room, scene)[1][i]
        row = {"frame": f"{room}/{scene}/{frame}", "changed_share": round(float(gt.mean()), 4)}
        for setting, without in (("same_view", None), ("cross_view", frame)):
            out = prediction(room, scene, without)
            pred = binarize(out.probs[i], threshold, min_area)
            keep = len(ref_names) - (without in ref_names)
            row[setting] = {"f1": round(frame_f1(pred, gt), 4), "reference_frames": keep,
                            "false_alarm_share": round(float((pred & ~gt).mean()), 4),
                            "candidates": len(out.candidates[i]),
                            "aligned_candidates": None if out.aligned is None else out.aligned[i]}
            if overlays is not None:
                vis = query.astype(np.float32)
                vis[pred] = 0.5 * vis[pred] + 0.5 * np.array([255, 0, 0])
                vis = np.ascontiguousarray(vis.astype(np.uint8))
                contours, _ = cv2.findContours(gt.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
                cv2.drawContours(vis, contours, -1, (0, 255, 0), 2)
                write_image(Path(overlays) / f"{room}_{scene}_{Path(frame).stem}_{setting}.png", vis)
        rows.append(row)
    summary = {s: {"f1": round(float(np.mean([r[s]["f1"] for r in rows])), 4),
                   "false_alarm_share": round(float(np.mean([r[s]["false_alarm_share"] for r in rows])), 4)}
               for s in ("same_view", "cross_view")}
    return {"model": str(model), "precision": predictor.precision, "frames": rows,
            **summary,
            "cross_to_same_view": round(summary["cross_view"]["f1"] / max(summary["same_view"]["f1"], 1e-9), 3)}


def real_table(result: dict) -> str:
    lines = [f"real dev frames, model {result['model']}: frame-wise F1 (share of the frame falsely marked) "
             "[candidates the prior aligned by a homography / candidates]",
             f"{'query frame':32s} {'same-view':>24s} {'cross-view':>24s}"]

    def cell(r: dict) -> str:
        aligned = "" if r.get("aligned_candidates") is None else f" [{r['aligned_candidates']}/{r['candidates']}]"
        return f"{r['f1']:.3f} ({100 * r['false_alarm_share']:4.1f} %){aligned}"

    for row in result["frames"]:
        lines.append(f"{row['frame']:32s} {cell(row['same_view']):>24s} {cell(row['cross_view']):>24s}")
    lines.append(f"{'mean':32s} {cell(result['same_view']):>24s} {cell(result['cross_view']):>24s}")
    lines.append(f"cross-view / same-view F1: {result['cross_to_same_view']:.2f}")
    return "\n".join(lines)


def evaluate_no_change(model: str | Path, real: Path, split: str = "test", precision: str = "auto") -> dict:
    """Real no-change photo sets (``real/hope_nochange``; ``split`` "test": the scenes held out of training,
    "train": the ones trained on): every ordered pair of a scene's photos, one the reference and another the
    query (other viewpoint, other lighting); nothing moved, so every marked pixel is a false alarm. The
    share of query frames with any mark (the issue's figure) and of pixels marked."""
    net, info = load_model(model)
    threshold, min_area = mask_settings(info)
    predictor = VSCDPredictor(net, precision=precision)
    rows = []
    for scene in data.no_change_scenes(real, split):
        photos = data.scene_photos(scene)
        for i, j in itertools.permutations(range(len(photos)), 2):
            pred = binarize(predictor.predict([photos[i]], [photos[j]]).probs[0], threshold, min_area)
            rows.append({"scene": scene.name, "reference": i, "query": j, "marked_share": round(float(pred.mean()), 5)})
    marked = [r["marked_share"] > 0 for r in rows]
    return {"model": str(model), "precision": predictor.precision, "split": split, "frames": rows,
            "frames_marked": int(sum(marked)), "frames_total": len(rows),
            "frames_marked_share": round(float(np.mean(marked)), 4),
            "pixels_marked_share": round(float(np.mean([r["marked_share"] for r in rows])), 5)}


def no_change_table(result: dict) -> str:
    lines = [f"real no-change photo sets ({result['split']} scenes), model {result['model']}: "
             "every ordered pair of a scene's photos, reference -> query"]
    lines += [f"  {r['scene']} photo {r['reference']} -> {r['query']}: {100 * r['marked_share']:.2f} % of the "
              "frame marked" for r in result["frames"] if r["marked_share"] > 0]
    lines.append(f"frames with any mark: {result['frames_marked']} of {result['frames_total']} "
                 f"({100 * result['frames_marked_share']:.0f} %); "
                 f"pixels marked {100 * result['pixels_marked_share']:.2f} %")
    return "\n".join(lines)
