"""Train the bundled segmenter on generated frames (``annotate train segmenter``).

    annotate train segmenter --out annotator/segment/bundled

renders training frames from pairs TRAIN_SEEDS + i (default and hard presets) and validation
frames from VAL_SEEDS + i, trains with AdamW and a cosine schedule, keeps the checkpoint with
the best validation IoU, and exports encoder.onnx / decoder.onnx plus model.json.

SAM's interactive protocol: the last prompt of every crop is made in the loop from the model's
own predictions — one click (best of the multimask outputs), then one or two corrective clicks
drawn on its current error, each round fed its previous low-res logits — and only the last round
is trained, so that an added click learns to fix what the model itself got wrong.

A conf with ``fine_tune: "decoder"`` starts from a model already made (``--init``, read back from its
ONNX graphs by ``export.import_onnx``) and trains its mask decoder only, in eval mode (the imported
BatchNorms are folded; their statistics must not move); the encoder — also VSCDNet's frozen
backbone — is copied unchanged. ``outside_weight`` adds the share of each box prompt's mask outside
its box (+ the post-processing's margin) to the loss: what the model leaks far from a box.
"""

from __future__ import annotations

import itertools
import json
import shutil
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from annotator.errors import CACHE_ERRORS, InputError, warn
from annotator.io.atomic import atomic_file, write_json
from annotator.io import real_photos
from annotator.segment import data, real_data
from annotator.segment.export import export, import_onnx
from annotator.segment.prompt_region import BOX_MARGIN
from annotator.segment.modeling.segmenter import Architecture, PromptableSegmenter
from annotator.training import bce_dice, fit, seed_everything

BUNDLED = {"train_pairs": 60, "hard_pairs": 12, "val_pairs": 6, "frames_per_recording": 8,
           "iters": 2400, "batch": 8, "prompts": 3, "crop": 384, "lr": 2e-3, "weight_decay": 1e-4,
           "val_every": 300, "seed": 0, "threads": 2, "distractors": 0.0, "interactive": False}
# issue 16's capacity: 3.6x the parameters, the embedding 49 ms at 640x480 on 2 cores
LARGE = {"encoder_widths": [16, 48, 128], "encoder_blocks": 4, "decoder_width": 64, "decoder_fine": 16}

WHOLE = 1024  # a crop of the SAM-resized frame's full size: the whole frame, where a mask's far regions can lie
# issue 16's leak: the base (``--init``) fine-tuned, decoder only, with the masks' share outside their box in the
# loss, on whole frames only or on crops with every 2nd batch whole frames
TIGHT = dict(BUNDLED, fine_tune="decoder", crop=WHOLE, batch=4, iters=600, lr=3e-4, val_every=200, seed=7,
             outside_weight=3.0)
TIGHT_MIXED = dict(BUNDLED, fine_tune="decoder", iters=900, lr=3e-4, val_every=300, seed=7, outside_weight=3.0,
                   whole_every=2, whole_batch=4)

# issue 31: the shipped weights fine-tuned whole (encoder and decoder) on a mix of generated frames and real photos
# with masks (COCO polygons, DAVIS frames; ``real_data``), large real objects also shown scaled to fit the crop
REAL = dict(BUNDLED, fine_tune="all", iters=1500, lr=6e-4, val_every=250, seed=11,
            real={"share": 0.6, "davis_every": 4, "min_area": 400, "fit_large": 0.7})
# its second stage (``--init`` the shipped ``bundled-real`` weights): more real crops, a lower rate, new samples
REAL_SECOND = dict(REAL, iters=1800, lr=4e-4, seed=12, real=dict(REAL["real"], share=0.7))
# the capacity lever on the same mix: the larger architecture trained from scratch (no base model of its size exists)
REAL_LARGE = dict(REAL, fine_tune=None, arch=LARGE, iters=2400, lr=2e-3, val_every=300, seed=13)

confs = {  # the trials' figures are in the model card
    "bundled": BUNDLED,
    "bundled-tight": TIGHT,
    "bundled-tight-mixed": TIGHT_MIXED,
    "bundled-v2": dict(BUNDLED, distractors=0.35, interactive=True),
    "bundled-v3": dict(BUNDLED, distractors=0.35, interactive=True, arch=LARGE),
    "bundled-large": dict(BUNDLED, arch=LARGE),
    "bundled-real": REAL,
    "bundled-real-2": REAL_SECOND,
    "bundled-real-large": REAL_LARGE,
    "smoke": {"train_pairs": 2, "hard_pairs": 0, "val_pairs": 1, "frames_per_recording": 3,
              "iters": 4, "batch": 2, "prompts": 2, "crop": 256, "lr": 1e-3, "weight_decay": 1e-4,
              "val_every": 2, "seed": 0, "threads": 2, "distractors": 0.5, "interactive": True,
              "arch": {"encoder_widths": [8, 16, 32], "encoder_blocks": 2, "decoder_width": 16, "decoder_fine": 8}},
}
confs["smoke-tight"] = dict(confs["smoke"], fine_tune="decoder", outside_weight=3.0, interactive=False)
confs["smoke-real"] = dict(confs["smoke"], fine_tune="all", interactive=False,
                           real={"share": 0.5, "davis_every": 20, "min_area": 400, "fit_large": 0.7})
FINE_TUNES = (None, "decoder", "all")


def _frames(cache: Path, name: str, seed: int, pairs: int, preset: str, per_rec: int, progress: bool):
    path = cache / f"{name}_{preset}_{seed}_{pairs}_{per_rec}.npz"
    if path.is_file():
        try:
            return data.load_frames(path)
        except CACHE_ERRORS:  # truncated by a full disk or a broken copy: render again
            warn(f"{path}: corrupt frame cache; rendering the frames again")
    frames = data.render_frames(seed, pairs, preset, per_rec, progress) if pairs else []
    if frames:
        with atomic_file(path) as tmp:
            data.save_frames(frames, tmp)
    return frames


def _batch(sampler: data.CropSampler, n: int):
    parts = [sampler.sample() for _ in range(n)]
    n_pts = max(p[1].shape[1] for p in parts)

    def pad(a, fill):  # (P, N, ...) → (P, n_pts, ...)
        out = np.full((a.shape[0], n_pts, *a.shape[2:]), fill, np.float32)
        out[:, : a.shape[1]] = a
        return out

    image = torch.from_numpy(np.stack([p[0] for p in parts]))
    points = torch.from_numpy(np.concatenate([pad(p[1], 0.0) for p in parts]))
    labels = torch.from_numpy(np.concatenate([pad(p[2], -1.0) for p in parts]))
    mask_input = torch.from_numpy(np.concatenate([p[3] for p in parts]))
    has_mask = torch.from_numpy(np.concatenate([p[4] for p in parts]))
    gt = torch.from_numpy(np.concatenate([p[5] for p in parts])).float()
    return image, points, labels, mask_input, has_mask, gt


def _forward(model, batch, prompts: int):
    image, points, labels, mask_input, has_mask, gt = batch
    emb = model.image_encoder(image).repeat_interleave(prompts, 0)
    low, iou = model.decode(emb, points, labels, mask_input, has_mask)
    half = (gt.shape[-2] // 2, gt.shape[-1] // 2)  # the loss at half the crop resolution: 4x cheaper
    logits = F.interpolate(low, size=half, mode="bilinear", align_corners=False)
    target = F.interpolate(gt[:, None], size=half, mode="area")[:, 0]
    return logits, iou, target


def _interactive(model, batch, prompts: int, rng: np.random.Generator):
    """``batch`` with the last prompt of every crop replaced by a round of SAM's interactive protocol
    on the model's own predictions (no gradient through the earlier rounds)."""
    image, points, labels, mask_input, has_mask, gt = batch
    slots = torch.arange(prompts - 1, len(gt), prompts)
    gt_np = gt[slots].numpy() > 0.5
    clicks = [[data.central_click(g) if rng.random() < 0.5 else np.array(data.interior_click(rng, g), np.float32)]
              for g in gt_np]
    click_labels = [[1] for _ in gt_np]
    with torch.no_grad():
        emb = model.image_encoder(image)
        low, iou = model.decode(emb, *_points(clicks, click_labels), torch.zeros_like(mask_input[slots]),
                                torch.zeros(len(slots)))
        best = iou[:, 1:].argmax(1) + 1
        low = low[torch.arange(len(slots)), best][:, None]
        for round_ in range(int(rng.integers(1, 3))):
            pred = F.interpolate(low, size=gt.shape[-2:], mode="bilinear", align_corners=False)[:, 0].numpy() > 0
            for i, (p, g) in enumerate(zip(pred, gt_np)):
                corr = data.sampled_corrective_click(rng, p, g)
                if corr is not None:
                    clicks[i].append(corr[0])
                    click_labels[i].append(corr[1])
            if round_ == 0 and rng.random() < 0.5:
                break
            low = model.decode(emb, *_points(clicks, click_labels), low, torch.ones(len(slots)))[0][:, :1]
    pts, labs = _points(clicks, click_labels)
    n = max(points.shape[1], pts.shape[1])
    points = torch.cat([points, torch.zeros(len(points), n - points.shape[1], 2)], 1)
    labels = torch.cat([labels, torch.full((len(labels), n - labels.shape[1]), -1.0)], 1)
    points[slots], labels[slots] = 0.0, -1.0
    points[slots, :pts.shape[1]], labels[slots, :labs.shape[1]] = pts, labs
    mask_input, has_mask = mask_input.clone(), has_mask.clone()
    mask_input[slots], has_mask[slots] = low, 1.0
    return image, points, labels, mask_input, has_mask, gt


def _points(clicks: list[list[np.ndarray]], labels: list[list[int]]) -> tuple[torch.Tensor, torch.Tensor]:
    n = max(len(c) for c in clicks)
    pts = torch.zeros(len(clicks), n, 2)
    labs = torch.full((len(clicks), n), -1.0)
    for i, (c, lab) in enumerate(zip(clicks, labels)):
        pts[i, :len(c)] = torch.from_numpy(np.stack(c))
        labs[i, :len(lab)] = torch.tensor(lab, dtype=torch.float32)
    return pts, labs


def _outside_share(logits: torch.Tensor, points: torch.Tensor, labels: torch.Tensor, stride: float) -> torch.Tensor:
    """The mean, over the prompts with a box, of the single-mask output's probability mass outside the box grown
    by ``BOX_MARGIN`` per side (``prompt_region.outside_box_share``, made differentiable); ``logits`` (B, 4, h, w)
    on the crop at ``stride`` crop pixels per cell, ``points`` (B, N, 2) in crop pixels."""
    first, second = (labels == 2).float(), (labels == 3).float()  # a box's two corners
    has_box = first.amax(1) > 0
    if not has_box.any():
        return logits.new_zeros(())
    (x0, y0), (x1, y1) = ((points * c[..., None]).sum(1).T for c in (first, second))
    dx, dy = BOX_MARGIN * (x1 - x0), BOX_MARGIN * (y1 - y0)
    ys, xs = ((torch.arange(n, dtype=torch.float32) + 0.5) * stride for n in logits.shape[-2:])
    in_x = (xs >= (x0 - dx)[:, None]) & (xs <= (x1 + dx)[:, None])
    in_y = (ys >= (y0 - dy)[:, None]) & (ys <= (y1 + dy)[:, None])
    outside = 1.0 - (in_y[:, :, None] & in_x[:, None, :]).float()
    prob = torch.sigmoid(logits[:, 0])
    share = (prob * outside).sum((1, 2)) / (prob.sum((1, 2)) + 1.0)
    return share[has_box].mean()


def _losses(logits, iou_pred, gt):
    target = gt[:, None].expand_as(logits)
    per_mask = bce_dice(logits, target, (2, 3))  # (B, 4)
    with torch.no_grad():
        hard = logits > 0
        inter = (hard & (target > 0.5)).sum((2, 3)).float()  # IoU against the area-averaged target
        union = (hard | (target > 0.5)).sum((2, 3)).float().clamp(min=1)
        actual = inter / union
    loss = per_mask[:, 0] + per_mask[:, 1:].min(1).values
    return loss.mean() + F.mse_loss(iou_pred, actual), actual


def check_init(conf: dict, init: Path | None) -> None:
    """Before any work: a conf that fine-tunes has the model it starts from (``init``), only such a conf takes one,
    and ``init`` holds a model made by this module with ``conf``'s architecture."""
    if conf.get("fine_tune") not in FINE_TUNES:
        raise ValueError(f"unknown fine_tune {conf['fine_tune']!r}: only 'decoder' or 'all'")
    if init is None:
        if conf.get("fine_tune"):
            raise InputError("this --conf fine-tunes a model: give it with --init DIR (a folder made by "
                             "'annotate train segmenter', e.g. with the default conf)")
        return
    if not conf.get("fine_tune"):
        raise InputError(f"--init: this --conf trains from scratch; use a conf that fine-tunes "
                         f"({', '.join(sorted(k for k, c in confs.items() if c.get('fine_tune')))})")
    missing = [n for n in ("encoder.onnx", "decoder.onnx", "model.json") if not (init / n).is_file()]
    if missing:
        raise InputError(f"{init}: not a model made by 'annotate train segmenter' (no {', '.join(missing)})")
    try:
        arch = json.loads((init / "model.json").read_text())["conf"].get("arch", {})
    except (ValueError, KeyError, TypeError, AttributeError):
        raise InputError(f"{init / 'model.json'}: unreadable or without its training conf; give a folder "
                         "'annotate train segmenter' wrote") from None
    if arch != conf.get("arch", {}):
        raise InputError(f"{init}: its architecture {arch or 'default'} is not the conf's "
                         f"{conf.get('arch') or 'default'}")


def check_real(conf: dict, real: Path | None) -> None:
    """Before any work: a conf that learns from real photos has them (``real``: a ``real_train`` folder)."""
    if "real" not in conf:
        if real is not None:
            raise InputError(f"--real: this --conf trains on generated frames only; use one that reads real photos "
                             f"({', '.join(sorted(k for k, c in confs.items() if 'real' in c))})")
        return
    if real is None:
        raise InputError("this --conf learns from real photos: give their folder with --real DIR "
                         "(e.g. ../shared/data/real_train, with coco128_seg/ and davis2016/)")
    real_photos.coco_images(real / "coco128_seg")
    real_photos.davis_videos(real / "davis2016")


def main(conf: dict, out_dir: Path, cache: Path, progress: bool = True, init: Path | None = None,
         real: Path | None = None) -> dict:
    """Train with ``conf`` (a conf that fine-tunes starts from the model in ``init``; one with ``real`` settings
    also learns from the real photos in ``real``) and write the model to ``out_dir``; returns what model.json
    records."""
    check_init(conf, init)
    check_real(conf, real)
    seed_everything(conf["seed"], conf["threads"])
    t0 = time.perf_counter()
    per = conf["frames_per_recording"]
    train = _frames(cache, "train", data.TRAIN_SEEDS, conf["train_pairs"], "default", per, progress)
    train += _frames(cache, "train", data.TRAIN_SEEDS + 500_000, conf["hard_pairs"], "hard", max(2, per // 2), progress)
    val = _frames(cache, "val", data.VAL_SEEDS, conf["val_pairs"], "default", per, progress)
    render_s = time.perf_counter() - t0
    sampler = data.CropSampler(train, conf["crop"], conf["prompts"], seed=conf["seed"],
                               distractors=conf["distractors"])
    every = conf.get("whole_every")  # every so many steps a batch of whole frames instead of crops
    whole = every and data.CropSampler(train, WHOLE, conf["prompts"], seed=conf["seed"] + 2,
                                       distractors=conf["distractors"])
    rng = np.random.default_rng(conf["seed"] + 1)
    val_batches = [_batch(data.CropSampler(val, conf["crop"], conf["prompts"], seed=123), conf["batch"])
                   for _ in range(6)]
    real_conf, real_counts = conf.get("real"), {}
    if real_conf:  # real photos mixed in; the checkpoint is chosen on generated and held-out real crops alike
        real_train, real_val = (real_data.real_frames(real, split, real_conf["davis_every"])
                                for split in real_photos.SPLITS)
        real_counts = {"real_train_frames": len(real_train), "real_held_out_frames": len(real_val)}
        photos = data.CropSampler(real_train, conf["crop"], conf["prompts"], seed=conf["seed"] + 3,
                                  min_area=real_conf["min_area"], fit_large=real_conf["fit_large"])
        sampler = data.Mixture([sampler, photos], [1 - real_conf["share"], real_conf["share"]], seed=conf["seed"] + 4)
        held_out = data.CropSampler(real_val, conf["crop"], conf["prompts"], seed=124, min_area=real_conf["min_area"],
                                    fit_large=real_conf["fit_large"])
        val_batches += [_batch(held_out, conf["batch"]) for _ in range(6)]
    arch = Architecture(**conf.get("arch", {}))
    model = PromptableSegmenter(arch) if init is None else import_onnx(init, arch)
    trained = model.mask_decoder if conf.get("fine_tune") == "decoder" else model
    model.requires_grad_(False)
    trained.requires_grad_(True)
    last = {}

    def losses(batch):
        logits, iou, gt = _forward(model, batch, conf["prompts"])
        loss, actual = _losses(logits, iou, gt)
        outside = _outside_share(logits, batch[1], batch[2], batch[0].shape[-1] / logits.shape[-1])
        return loss + conf.get("outside_weight", 0.0) * outside, actual, outside

    steps = itertools.count(1)

    def step():
        model.train(init is None)  # an imported model's BatchNorms are folded: eval mode throughout
        n = next(steps)
        batch = _batch(whole, conf["whole_batch"]) if every and n % every == 0 else _batch(sampler, conf["batch"])
        if conf["interactive"]:
            model.eval()  # the earlier rounds as at inference (BatchNorm's running statistics)
            batch = _interactive(model, batch, conf["prompts"], rng)
            model.train(init is None)
        last["loss"], _, outside = losses(batch)
        return last["loss"], {"loss": f"{last['loss'].item():.3f}", "outside": f"{outside.item():.3f}"}

    def validate(it: int):
        model.eval()
        with torch.no_grad():
            figures = [losses(b) for b in val_batches]
        ious = [actual[:, 0].mean().item() for _, actual, _ in figures]
        val_iou = float(np.mean(ious))
        record = {"iter": it, "train_loss": round(last["loss"].item(), 4), "val_iou_mask0": round(val_iou, 4),
                  "val_outside": round(float(np.mean([o.item() for _, _, o in figures])), 4)}
        if real_conf:  # the generated crops first, then the held-out real ones
            record.update(val_iou_generated=round(float(np.mean(ious[:6])), 4),
                          val_iou_real=round(float(np.mean(ious[6:])), 4))
        return val_iou, record

    result = fit(trained.parameters(), conf, step, validate,
                 lambda: {k: v.clone() for k, v in model.state_dict().items()}, "train segmenter", progress)
    best, history = result.best, result.history
    model.load_state_dict(result.best_state)
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.save(model.state_dict(), out_dir / "segmenter.pt")
    export(model, out_dir)
    info = {"conf": conf, "train_seeds": [data.TRAIN_SEEDS, data.TRAIN_SEEDS + conf["train_pairs"]],
            "train_seeds_hard": [data.TRAIN_SEEDS + 500_000, data.TRAIN_SEEDS + 500_000 + conf["hard_pairs"]],
            "val_seeds": [data.VAL_SEEDS, data.VAL_SEEDS + conf["val_pairs"]],
            "train_frames": len(train), "val_frames": len(val), "render_seconds": round(render_s, 1),
            "train_seconds": round(time.perf_counter() - t0 - render_s, 1), "best_val_iou_mask0": round(best, 4),
            "history": history, "parameters": sum(p.numel() for p in model.parameters()),
            "torch": torch.__version__}
    info.update(real_counts)
    if conf.get("fine_tune") == "decoder":  # the encoder stays the one it started from, bit for bit
        shutil.copyfile(init / "encoder.onnx", out_dir / "encoder.onnx")
    if init is not None:
        info["init"] = json.loads((init / "model.json").read_text())
    write_json(out_dir / "model.json", info)
    return info
