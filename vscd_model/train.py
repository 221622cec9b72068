"""Train VSCDNet on generated pairs (``annotate train model``).

Train / validation splits are disjoint generator seeds (``data.SPLITS``); the checkpoint, its
mask threshold and minimum region size are chosen on validation F1 (the paper's protocol, 32
keyframes), never on test.
Loss: BCE-with-logits + soft Dice per query keyframe, plus (our addition, weight
``align_weight``; 0 gives the paper's loss) the cross-entropy of P_frame against the exact view
overlap, which teaches a from-scratch encoder to match frames, and (weight ``flow_weight``) a
robust L1 of the patch flow against the exact flow from the generator's depth and poses, which
teaches the learned matching projection to align patches. AdamW, gradient clipping 1.0.
"""

from __future__ import annotations

import copy
import hashlib
import json
import shutil
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from annotator.errors import InputError
from annotator.io.atomic import atomic_file, write_json
from annotator.segment.onnx_models import BUNDLED_DIR as SEGMENTER_DIR
from annotator.training import bce_dice, fit, seed_everything
from vscd_model import data, transforms
from annotator.synth import backdrop
from vscd_model.build import CARD, WEIGHTS, build_model, load_model, trainable_state
from vscd_model.modeling.segmenter_encoder import TunedSegmenterEncoder, make_resizable
from vscd_model.postprocess import (MIN_AREAS, THRESHOLDS, best_setting, binarize, frame_f1, region_scores,
                                   sighting_score)
from vscd_model.prior_flow import FlowPrior

SMALL_ENCODER = {"name": "small", "embed_dim": 64, "widths": [16, 32, 64], "input_size": 192}
SEGMENTER_ENCODER = {"name": "segmenter", "onnx": "encoder.onnx", "input_size": 256, "scale": 2}
BUNDLED_HEADS = {"prior_flow": True, "match_channels": 64, "pixel_residual": True, "decoder_widths": [64, 32, 16]}

confs = {
    "bundled": {
        "model": {"encoder": SEGMENTER_ENCODER, "heads": BUNDLED_HEADS},
        "pairs": {"train-default": 96, "train-hard": 4, "val-default": 8, "val-hard": 2},
        "query_frames": 6, "ref_frames": 12, "iters": 2500, "lr": 1e-3, "weight_decay": 0.01,
        "align_weight": 0.5, "flow_weight": 0.2, "val_every": 250, "val_keyframes": 32, "seed": 0, "threads": 2,
    },
    "smoke": {
        "model": {"encoder": dict(SMALL_ENCODER, input_size=64), "heads": {}},
        "pairs": {"train-default": 1, "val-default": 1}, "synth": {"frames": [8, 10], "size": [96, 72]},
        "query_frames": 3, "ref_frames": 4, "iters": 4, "lr": 1e-3, "weight_decay": 0.01,
        "align_weight": 0.5, "flow_weight": 0.2, "val_every": 2, "val_keyframes": 4, "seed": 0, "threads": 2,
    },
}
confs["smoke-segmenter"] = dict(confs["smoke"], model={"encoder": dict(SEGMENTER_ENCODER, input_size=64),
                                                       "heads": BUNDLED_HEADS})
# The bundled model continued (--init vscd_model/bundled, its own frozen encoder kept) on a mix with real images
# (--real ../shared/data/real_train): pairs on the real sweep with objects cut from real photos, no-change
# stretches of the sweep, real no-change photo sets; ``mix`` is each source's share of the samples.
confs["bundled-real"] = dict(
    confs["bundled"],
    model={"encoder": SEGMENTER_ENCODER, "heads": dict(BUNDLED_HEADS, residual_scale=2)},  # as the bundled runs
    pairs={"train-default": 24, "train-backdrop": 24, "train-backdrop-nochange": 8, "val-default": 4,
           "val-backdrop": 4},
    no_change_scenes=True, mix={"generated": 0.4, "backdrop": 0.35, "no-change": 0.25},
    iters=1000, lr=3e-4, val_every=200, seed=1)
# bundled-real's first stage continued: the backdrop pairs also under a new directional light,
# more no-change samples, and no-change pairs in validation, so the checkpoint and its calibration pay for false
# alarms (a frame without change scores F1 0 with any mark). Tried, not shipped: bundled_real's model card.
confs["bundled-real-2"] = dict(
    confs["bundled-real"],
    pairs={"train-default": 24, "train-backdrop": 24, "train-backdrop-nochange": 8, "train-backdrop-relit": 8,
           "train-backdrop-nochange-relit": 8, "val-default": 4, "val-backdrop": 4, "val-backdrop-nochange-relit": 4},
    mix={"generated": 0.35, "backdrop": 0.35, "no-change": 0.3}, iters=800, lr=2e-4, val_every=200, seed=2)
# bundled-real's heads continued on the same mix over the segmenter's real-trained encoder (issue 31's weights, frozen)
# instead of the base encoder it kept, so the features compared across frames have seen real objects.
confs["bundled-real-3"] = dict(confs["bundled-real"], encoder_from="segmenter", iters=800, seed=3)
# bundled-real continued on the same mix with its encoder learning too (at 0.3 of the heads' rate): the frames reach
# the encoder flipped and photometrically changed, as they cannot when its tokens are cached.
confs["bundled-real-tuned"] = dict(confs["bundled-real"], train_encoder=0.3, iters=800, lr=2e-4, seed=4)
# bundled-real-tuned trained longer, and chosen and calibrated on a validation set that also holds no-change pairs, a
# fifth of it, so false alarms cost the choice: the shipped bundled-real's second stage (--init its first stage).
confs["bundled-real-tuned-2"] = dict(
    confs["bundled-real-tuned"], pairs=dict(confs["bundled-real"]["pairs"], **{"val-backdrop-nochange": 2}),
    iters=1200, seed=5)
# bundled-real's second stage (--init: its folder) continued with, besides its mix, backdrop pairs whose reference
# looks at the query's surfaces from other directions (viewpoint 1): the shipped bundled-real's third stage.
confs["bundled-real-wide"] = dict(
    confs["bundled-real-tuned-2"], pairs=dict(confs["bundled-real-tuned-2"]["pairs"], **{"train-backdrop-wide": 16}),
    iters=800, lr=1e-4, seed=6)
# bundled-real-wide with the alignment (P_frame against the exact view overlap) and flow losses weighted 3x: the
# alignment and confidence heads learning more from the real pairs' exact geometry. Tried, not shipped (model card).
confs["bundled-real-aligned"] = dict(confs["bundled-real-wide"], align_weight=1.5, flow_weight=0.6, iters=400, seed=7)
confs["smoke-real"] = dict(
    confs["smoke-segmenter"], pairs={"train-default": 1, "train-backdrop": 1, "val-backdrop": 1},
    synth={"frames": [4, 6], "size": [96, 72]}, no_change_scenes=True,
    mix={"generated": 0.4, "backdrop": 0.35, "no-change": 0.25}, iters=4)


def make_conf(name: str, encoder: str = "small", sam_checkpoint: Path | None = None, input_size: int | None = None,
              iters: int | None = None, lr: float | None = None) -> dict:
    """A named conf with the frame encoder and the step count / learning rate overridden."""
    conf = confs[name]
    if encoder == "sam_vit_b":
        if not sam_checkpoint:
            raise InputError("--encoder sam_vit_b needs --sam-checkpoint PATH (sam_vit_b_01ec64.pth)")
        enc = {"name": "sam_vit_b", "checkpoint": str(Path(sam_checkpoint).resolve()), "input_size": input_size or 1024}
        # SAM's tokens sit at stride 16: one more x2 decoder step, so the default widths (halving per step)
        conf = dict(conf, model={"encoder": enc, "heads": dict(conf["model"]["heads"], decoder_widths=None)})
    return dict(conf, **{k: v for k, v in (("iters", iters), ("lr", lr)) if v is not None})


def mask_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """BCE-with-logits + soft Dice, per frame, averaged over frames."""
    return bce_dice(logits, target, (1, 2, 3)).mean()


def _flow_targets(out, s: data.Sample, reach: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Exact flow of each candidate and the tokens it is defined on (visible, and within reach of
    where the window search starts: the prior flow, or no flow)."""
    if s.geometry is None:
        return None
    qi = np.array([i for i, cand in enumerate(out.candidates) for _ in cand])
    si = np.array([r for cand in out.candidates for r in cand])
    target, valid = data.token_flow(s.geometry, s.query_index[qi], s.ref_index[si], out.displacement.shape[-1])
    start = out.prior.numpy() if out.prior is not None else 0
    valid &= (np.abs(target - start) <= reach).all(1)
    return (target, valid) if valid.any() else None


def flow_loss(out, s: data.Sample, reach: float) -> torch.Tensor:
    """Charbonnier distance of each candidate's patch flow to the exact flow, over the tokens whose
    surface point is visible in the candidate reference and within the correspondence's reach."""
    targets = _flow_targets(out, s, reach)
    if targets is None:
        return out.displacement.sum() * 0
    err = torch.sqrt(((out.displacement - torch.from_numpy(targets[0])) ** 2).sum(1) + 0.01)
    return err[torch.from_numpy(targets[1])].mean()


def flow_error(out, s: data.Sample, reach: float) -> tuple[float, float, float] | None:
    """Mean end-point error (tokens) of the patch flow, of no flow at all and of the prior flow
    (NaN without one), or None without targets."""
    targets = _flow_targets(out, s, reach)
    if targets is None:
        return None
    target, valid = targets
    epe = lambda flow: float(np.linalg.norm(flow - target, axis=1)[valid].mean())  # noqa: E731
    return (epe(out.displacement.float().numpy()), epe(np.zeros_like(target)),
            epe(out.prior.numpy()) if out.prior is not None else float("nan"))


def alignment_loss(matching: torch.Tensor, overlap: torch.Tensor) -> torch.Tensor:
    """Cross-entropy of P_frame rows against the normalised overlap (rows with no overlap skipped)."""
    total = overlap.sum(1)
    keep = total > 1e-3
    if not keep.any():
        return matching.sum() * 0
    target = overlap[keep] / total[keep, None]
    return -(target * torch.log(matching[keep].clamp_min(1e-8))).sum(1).mean()


def forward(model, s: data.Sample):
    """The model on a sample, from its cached tokens when it has them."""
    prior = (FlowPrior(s.ref, out_size=model.flow_size(s.ref.shape[1])).set_query(s.query) if model.conf.prior_flow
             else None)
    if s.ref_tokens is not None:
        return model.forward_tokens(torch.from_numpy(s.ref_tokens).float(), torch.from_numpy(s.query_tokens).float(),
                                    transforms.to_tensor(s.query), transforms.to_tensor(s.ref), prior)
    return model(transforms.to_tensor(s.ref), transforms.to_tensor(s.query), prior)


def reach(model) -> int:
    """The largest displacement (tokens) the patch correspondence can express from where it starts."""
    if model.conf.prior_flow:
        return model.conf.window // 2
    return (model.conf.window // 2) * (2 ** (model.conf.coarse_levels + 1) - 1)


@torch.inference_mode()
def validate(model, pairs: list[data.PackedPair], keyframes: int, setting: tuple[float, float] | None = None) -> dict:
    """Validation F1 (mean over frames, then pairs) at sigmoid ≥ 0.5 and at the best threshold /
    minimum region size of the grid (the calibration shipped with the model), the patch flow's
    end-point error against the exact flow (with those of no flow and of the prior flow), and the
    regions' scores and bar for a single sighting at that best setting (or at ``setting``)."""
    model.eval()
    runs, flows = [], []
    for p in pairs:
        s = data.keyframe_sample(p, keyframes)
        out = forward(model, s)
        runs.append((torch.sigmoid(out.logits)[:, 0].numpy(), s.masks))
        if (e := flow_error(out, s, reach(model))) is not None:
            flows.append(e)

    def f1(threshold, min_area):
        return float(np.mean([np.mean([frame_f1(binarize(a, threshold, min_area), b) for a, b in zip(prob, masks)])
                              for prob, masks in runs]))

    (t, a), best, grid = best_setting(f1, THRESHOLDS, MIN_AREAS)
    epe, still, prior = (round(float(x), 3) for x in np.mean(flows, 0)) if flows else (None, None, None)
    at = setting or (t, a)
    regions = [r for prob, masks in runs for p, m in zip(prob, masks) for r in region_scores(p, m, *at)]
    return {"f1_at_0.5": grid[(0.5, 0.0)], "f1": best, "threshold": t, "min_area": a, "flow_epe": epe,
            "no_flow_epe": still, "prior_flow_epe": None if prior is None or np.isnan(prior) else prior,
            "sighting_score": sighting_score(regions), "regions": regions}


def _source(split: str) -> str:
    """The share of ``mix`` a split's pairs draw from."""
    if "nochange" in split:
        return "no-change"
    return "backdrop" if data.SPLITS[split][1] == "backdrop" else "generated"


def check_real(conf: dict, real: Path | None) -> None:
    """A conf with real sources needs ``--real`` (checked before any work), one without refuses it."""
    needs = conf.get("no_change_scenes") or any(data.SPLITS[s][1] == "backdrop" for s in conf["pairs"])
    if needs and real is None:
        raise InputError("this conf trains on real images: give --real DIR (e.g. ../shared/data/real_train)")
    if real is not None and not needs:
        raise InputError("--real goes with a conf that trains on real images (bundled-real, smoke-real)")
    if needs:
        data.no_change_scenes(real, "train")
        backdrop.read_sweep(Path(real) / data.BACKDROP_SWEEP)


def _token_cache(model, spec: dict, folder: Path) -> tuple:
    """(encoder, key): with a frozen encoder, tokens are computed once per frame and cached with the packed pairs
    under a key of the encoder's settings and of its ONNX file in ``folder``; (None, "") otherwise."""
    if not model.encoder.frozen:
        return None, ""
    blob = json.dumps(spec, sort_keys=True).encode()
    return model.encoder, hashlib.sha1(blob + ((folder / spec["onnx"]).read_bytes() if "onnx" in spec else b"")
                                       ).hexdigest()[:12]


def _pack_splits(model, spec: dict, folder: Path, pairs: dict[str, int], cache: Path, synth: dict | None,
                 progress: bool, real: Path | None) -> dict[str, list[data.PackedPair]]:
    """The splits' pairs generated and packed (their tokens cached: ``_token_cache``)."""
    encoder, key = _token_cache(model, spec, folder)
    return {name: data.pack_all(data.generate_split(name, n, cache, synth, progress, real), spec["input_size"],
                                cache, encoder, key, progress)
            for name, n in pairs.items()}


def main(conf: dict, out_dir: Path, cache: Path, progress: bool = True, init: Path | None = None,
         real: Path | None = None) -> dict:
    """Train (or, from ``init``'s weights and with its frozen encoder, continue training) and write the model
    folder; ``real`` is the real data folder the conf's real sources come from. A conf with ``encoder_from:
    segmenter`` continues ``init``'s heads over the bundled segmenter's encoder instead of ``init``'s; one with
    ``train_encoder`` trains the segmenter encoder too (at that share of the learning rate, its tokens then not
    cached) and writes what it learned into the folder's ONNX encoder."""
    check_real(conf, real)
    spec = conf["model"]["encoder"]
    if conf.get("train_encoder") and spec["name"] != "segmenter":
        raise InputError(f"train_encoder trains the segmenter's encoder; this conf's encoder is {spec['name']!r}")
    seed_everything(conf["seed"], conf["threads"])
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    start = previous = None
    if init is not None:
        start, previous = load_model(init)
        if previous["model"] != conf["model"]:
            raise InputError(f"{init}: its model settings differ from conf; continue training with the same conf")
    if spec["name"] == "segmenter":  # the frozen encoder ships in the model folder; continued, it is init's
        fresh = init is None or conf.get("encoder_from") == "segmenter"  # or the bundled segmenter's, made anew
        source = SEGMENTER_DIR / "encoder.onnx" if fresh else Path(init) / spec["onnx"]
        if fresh:
            make_resizable(source, out_dir / spec["onnx"])
        elif source.resolve() != (out_dir / spec["onnx"]).resolve():
            shutil.copyfile(source, out_dir / spec["onnx"])
    model = build_model(conf["model"], root=out_dir)
    if start is not None:
        model.load_state_dict(trainable_state(start), strict=False)
    parameters = sum(p.numel() for p in model.parameters())  # as it ships: a tuned encoder goes back into its ONNX
    if conf.get("train_encoder"):  # the segmenter's encoder learns too, at this share of the heads' rate
        model.encoder = TunedSegmenterEncoder(model.encoder)
    size = spec["input_size"]
    t0 = time.perf_counter()
    splits = _pack_splits(model, spec, out_dir, conf["pairs"], cache, conf.get("synth"), progress, real)
    sources = {name: _source(name) for name in splits}
    if conf.get("no_change_scenes"):
        encoder, key = _token_cache(model, spec, out_dir)
        splits["train-no-change-photos"] = [p for scene in data.no_change_scenes(real, "train")
                                            for p in data.pack_no_change(scene, size, cache, encoder, key)]
        sources["train-no-change-photos"] = "no-change"
    train = [(sources[name], p) for name, ps in splits.items() if name.startswith("train") for p in ps]
    val = [p for name, ps in splits.items() if name.startswith("val") for p in ps]
    data_s = time.perf_counter() - t0
    weights = None
    if "mix" in conf:  # each source its share of the samples, spread evenly over its pairs
        counts = {src: sum(1 for s, _ in train if s == src) for src in conf["mix"]}
        weights = [conf["mix"][src] / counts[src] for src, _ in train]
    sampler = data.KeyframeSampler([p for _, p in train], conf["query_frames"], conf["ref_frames"], conf["seed"],
                                   weights)
    last = {}

    def step():
        model.train()
        s = sampler.sample()
        out = forward(model, s)
        last["mask"] = mask_loss(out.logits, torch.from_numpy(s.masks)[:, None])
        align = alignment_loss(out.matching, torch.from_numpy(s.overlap))
        last["flow"] = flow_loss(out, s, reach(model)) if conf["flow_weight"] else torch.zeros(())
        loss = last["mask"] + conf["align_weight"] * align + conf["flow_weight"] * last["flow"]
        return loss, {"mask": f"{last['mask'].item():.3f}", "align": f"{align.item():.3f}",
                      "flow": f"{last['flow'].item():.2f}"}

    def validate_at(it: int):
        v = validate(model, val, conf["val_keyframes"])
        if progress:
            tqdm.write(f"iter {it}: validation F1 {v['f1']:.4f} (threshold {v['threshold']}, min region "
                       f"{v['min_area']:.1%}); {v['f1_at_0.5']:.4f} at 0.5; flow error {v['flow_epe']} tokens "
                       f"(no flow {v['no_flow_epe']}, prior {v['prior_flow_epe']})")
        return v["f1"], {"iter": it, "val_f1": round(v["f1"], 4), "val_f1_at_0.5": round(v["f1_at_0.5"], 4),
                         "threshold": v["threshold"], "min_area": v["min_area"],
                         "mask_loss": round(last["mask"].item(), 4), "flow_loss": round(last["flow"].item(), 4),
                         "val_flow_epe": v["flow_epe"]}

    t1 = time.perf_counter()
    heads = [p for n, p in model.named_parameters() if p.requires_grad and not n.startswith("encoder.")]
    groups = [{"params": heads}]
    if not model.encoder.frozen:
        encoder_lr = conf["lr"] * conf.get("train_encoder", 1.0)
        groups.append({"params": [p for p in model.encoder.parameters() if p.requires_grad], "lr": encoder_lr})
    result = fit(groups, conf, step, validate_at,
                 lambda: copy.deepcopy(trainable_state(model)), "train VSCDNet", progress)
    best, best_state, history = result.best, result.best_state, result.history
    train_s = time.perf_counter() - t1
    model.load_state_dict(best_state, strict=False)  # calibrate the chosen checkpoint on validation
    calibration = validate(model, val, conf["val_keyframes"])
    if isinstance(model.encoder, TunedSegmenterEncoder):  # shipped as the ONNX file, frozen again
        model.encoder.save(out_dir / spec["onnx"])
        best_state = {k: v for k, v in best_state.items() if not k.startswith("encoder.")}
    info = {
        "model": conf["model"], "keyframes": conf["val_keyframes"],
        "threshold": calibration["threshold"], "min_area": calibration["min_area"],
        "val_f1": round(calibration["f1"], 4), "sighting_score": calibration["sighting_score"],
        "val_flow_epe": calibration["flow_epe"], "val_no_flow_epe": calibration["no_flow_epe"],
        "val_prior_flow_epe": calibration["prior_flow_epe"],
        "splits": {name: {"seed": data.SPLITS[name][0], "preset": data.SPLITS[name][1], "pairs": n}
                   for name, n in conf["pairs"].items()},
        **({"synth": conf["synth"]} if conf.get("synth") else {}),
        **({"no_change_photos": [str(Path(s).name) for s in data.no_change_scenes(real, "train")]}
           if conf.get("no_change_scenes") else {}),
        "train": {k: conf[k] for k in ("query_frames", "ref_frames", "iters", "lr", "weight_decay", "align_weight",
                                       "flow_weight", "seed", "mix", "train_encoder") if k in conf},
        "best_val_f1": round(best, 4), "history": history,
        "train_seconds": round(train_s, 1), "data_seconds": round(data_s, 1),
        "parameters": parameters,
    }
    if previous is not None:
        info["continued_from"] = {k: previous[k] for k in ("train", "history", "train_seconds") if k in previous}
    with atomic_file(out_dir / WEIGHTS) as tmp:
        torch.save(best_state, tmp)
    write_json(out_dir / CARD, info)
    return info


def calibrate(folder: Path, cache: Path, real: Path | None = None, progress: bool = True) -> dict:
    """Measure a model folder's bar for a single sighting (``postprocess.sighting_score``, on the regions of its
    own threshold and minimum region) on its validation pairs (the splits its model.json names, generated anew
    where the cache lacks them) and write it into its model.json: for a model trained before the bar was
    calibrated. The weights, threshold and minimum region stay; the result gives the validation F1 measured
    beside the recorded one (they differ where the generator has changed since the model was trained)."""
    folder = Path(folder)
    model, info = load_model(folder)
    val = {name: split["pairs"] for name, split in info["splits"].items() if name.startswith("val")}
    if any(data.SPLITS[name][1] == "backdrop" for name in val):
        if real is None:
            raise InputError(f"{folder}: its validation pairs are drawn on real frames: give --real DIR "
                             "(e.g. ../shared/data/real_train)")
        backdrop.read_sweep(Path(real) / data.BACKDROP_SWEEP)  # a wrong folder is refused before any work
    splits = _pack_splits(model, info["model"]["encoder"], folder, val, cache, info.get("synth"), progress, real)
    setting = (info.get("threshold", 0.5), info.get("min_area", 0.0))
    v = validate(model, [p for ps in splits.values() for p in ps], info["keyframes"], setting)
    info["sighting_score"] = v["sighting_score"]
    write_json(folder / CARD, info)
    above = [true for score, true in v["regions"] if score >= v["sighting_score"]]
    return {"model": str(folder), "sighting_score": v["sighting_score"], "regions": len(v["regions"]),
            "regions_above": len(above), "precision_above": round(float(np.mean(above)), 3) if above else None,
            "val_f1": round(v["f1"], 4), "recorded_val_f1": info["val_f1"]}
