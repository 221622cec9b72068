"""Training and evaluation data for the bundled segmenter, made by the synthetic generator.

Frames are rendered from generated rooms (their instance maps give exact masks); samples are
crops of the SAM-resized image around one object with prompts drawn as an annotator gives them:
a box, one or a few clicks, a rough previous mask; the training loop adds corrective clicks on
the model's own errors (``sampled_corrective_click``). Augmentation: colour, noise, blur, JPEG,
real-photograph backgrounds pasted behind the object, and a copy of the object pasted near it (a
same-coloured distractor that is not the object: what makes masks leak off the prompt).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from annotator.boxes import corners
from annotator.ingest import keyframe_indices
from annotator.segment.transforms import SAM_MEAN, SAM_STD, ResizeLongestSide
from annotator.synth import generate, nuisance, textures
from annotator.synth.layout import POSTER_ID
from annotator.synth.render import SceneGeometry, rasterize, shade

TRAIN_SEEDS = 1_000_000  # pairs 1_000_000 + i train the bundled model
VAL_SEEDS = 2_000_000  # pairs 2_000_000 + i choose its checkpoint; evaluation uses other seeds
MIN_AREA = 80  # pixels at the render's resolution


@dataclass
class Frame:
    rgb: np.ndarray  # (H, W, 3) uint8
    instance: np.ndarray  # (H, W) int32


def segmentable_ids(instance: np.ndarray, min_area: int = MIN_AREA) -> list[int]:
    """Small objects and posters big enough to prompt (furniture and walls are left out)."""
    ids, counts = np.unique(instance, return_counts=True)
    return [int(i) for i, c in zip(ids, counts) if c >= min_area and (0 < i < 1000 or i >= POSTER_ID)]


def render_frames(seed: int, pairs: int, preset: str = "default", per_recording: int = 8,
                  progress: bool = True) -> list[Frame]:
    """Frames of ``pairs`` generated rooms (seeds seed .. seed+pairs-1), from all three states."""
    frames = []
    conf = generate.make_conf(preset)
    for index in tqdm(range(pairs), desc=f"render {preset} frames", disable=not progress):
        scene = generate.build_scene(conf, seed + index, 0)
        rng = np.random.default_rng([seed + index, 99])
        for rec in ("reference", "query", "auxiliary"):
            geometry = SceneGeometry(scene.room.solids(rec))
            poses = scene.poses[rec]
            for i in keyframe_indices(len(poses), per_recording):
                buf = rasterize(scene.camera, poses[i], geometry)
                rgb = shade(buf, scene.camera, poses[i], scene.room.textures, scene.lights[rec])
                frames.append(Frame(nuisance.sensor(rgb, rng, conf["noise_std"], conf["jpeg_quality"]), buf.instance))
    return frames


def save_frames(frames: list[Frame], path: Path) -> None:
    np.savez_compressed(path, rgb=np.stack([f.rgb for f in frames]), instance=np.stack([f.instance for f in frames]))


def load_frames(path: Path) -> list[Frame]:
    d = np.load(path)
    return [Frame(r, i) for r, i in zip(d["rgb"], d["instance"].astype(np.int32))]


# ---------------------------------------------------------------- prompts, as an annotator gives them

def central_click(mask: np.ndarray) -> np.ndarray:
    """The pixel deepest inside the mask (x, y): where a person clicks."""
    dt = cv2.distanceTransform(np.pad(mask.astype(np.uint8), 1), cv2.DIST_L2, 5)[1:-1, 1:-1]
    y, x = np.unravel_index(int(np.argmax(dt)), dt.shape)
    return np.array([x, y], np.float32)


def corrective_click(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, int] | None:
    """SAM's interactive protocol: click the centre of the largest error region; positive on a
    missed part, negative on a false one. None when the prediction is exact."""
    fn, fp = gt & ~pred, pred & ~gt
    best = None
    for err, label in ((fn, 1), (fp, 0)):
        if not err.any():
            continue
        dt = cv2.distanceTransform(np.pad(err.astype(np.uint8), 1), cv2.DIST_L2, 5)[1:-1, 1:-1]
        if best is None or dt.max() > best[0]:
            y, x = np.unravel_index(int(np.argmax(dt)), dt.shape)
            best = (dt.max(), np.array([x, y], np.float32), label)
    return None if best is None else (best[1], best[2])


def interior_click(rng: np.random.Generator, mask: np.ndarray, power: float = 0.0,
                   depth: np.ndarray | None = None) -> list[int]:
    """A pixel of ``mask`` (x, y) drawn with weight depth ** power (``depth``: the mask's distance
    transform; power 0: uniformly, 2: mostly deep inside, where a person clicks)."""
    inside = np.flatnonzero(mask.ravel())
    if power:
        p = depth.ravel()[inside] ** power
        k = inside[rng.choice(len(inside), p=p / p.sum())]
    else:
        k = inside[rng.integers(len(inside))]
    return [int(k % mask.shape[1]), int(k // mask.shape[1])]


def sampled_corrective_click(rng: np.random.Generator, pred: np.ndarray, gt: np.ndarray
                             ) -> tuple[np.ndarray, int] | None:
    """A corrective click on the current error (training's interactive protocol): an error region
    drawn by its area, a pixel in it drawn by its depth (so thin boundary bands get clicks too);
    positive on a missed part, negative on a false one. None when the prediction is exact."""
    err = pred != gt
    if not err.any():
        return None
    count, regions = cv2.connectedComponents(err.astype(np.uint8), connectivity=8)
    sizes = np.bincount(regions.ravel(), minlength=count)[1:].astype(np.float64)
    region = 1 + int(rng.choice(count - 1, p=sizes / sizes.sum()))
    inside = regions == region
    dt = cv2.distanceTransform(np.pad(inside.astype(np.uint8), 1), cv2.DIST_L2, 3)[1:-1, 1:-1]
    idx = np.flatnonzero(inside.ravel())
    weight = dt.ravel()[idx]
    k = idx[rng.choice(len(idx), p=weight / weight.sum())]
    y, x = divmod(int(k), gt.shape[1])
    return np.array([x, y], np.float32), int(gt[y, x])


def _random_prompt(rng: np.random.Generator, mask: np.ndarray, low_res: int):
    """(points (N, 2), labels (N,), mask_input (low_res, low_res) or None) for one object."""
    kind = rng.choice(["box", "click", "clicks", "box_click", "mask", "correct"], p=[0.3, 0.2, 0.15, 0.05, 0.1, 0.2])
    pts, labels, mask_input = [], [], None
    x0, y0, x1, y1 = corners(mask)
    w, h = x1 - x0 + 1, y1 - y0 + 1
    dt = cv2.distanceTransform(np.pad(mask.astype(np.uint8), 1), cv2.DIST_L2, 5)[1:-1, 1:-1]

    if kind in ("click", "clicks", "box_click", "mask", "correct"):
        pts.append(interior_click(rng, mask, 2.0, dt))
        labels.append(1)
    if kind == "clicks":
        ring = cv2.dilate(mask.astype(np.uint8), np.ones((31, 31), np.uint8)).astype(bool) & ~mask
        for _ in range(int(rng.integers(1, 3))):
            if rng.random() < 0.5 or not ring.any():
                pts.append(interior_click(rng, mask, 0.5, dt))
                labels.append(1)
            else:
                ring_idx = np.flatnonzero(ring.ravel())
                k = ring_idx[rng.integers(len(ring_idx))]
                pts.append([k % mask.shape[1], k // mask.shape[1]])
                labels.append(0)
    if kind in ("box", "box_click"):
        jitter = rng.normal(0, 0.05, 4) * np.array([w, h, w, h]) + rng.normal(0, 1.5, 4)
        b = np.array([x0, y0, x1, y1]) + jitter
        pts += [[b[0], b[1]], [b[2], b[3]]]
        labels += [2, 3]
    if kind in ("mask", "correct"):  # a rough previous mask; "correct" adds clicks on its errors
        m = _perturbed(rng, mask, strong=kind == "correct")
        if kind == "correct":
            prev = m.astype(bool)
            for _ in range(int(rng.integers(1, 3))):
                click = corrective_click(prev, mask)
                if click is None:
                    break
                pts.append(click[0].tolist())
                labels.append(click[1])
                prev = _fix_region(prev, mask, click[0])
        small = cv2.resize(m.astype(np.float32), (low_res, low_res), interpolation=cv2.INTER_AREA)
        mask_input = (cv2.GaussianBlur(small, (0, 0), 1.0) - 0.5) * 12
    return np.array(pts, np.float32), np.array(labels, np.float32), mask_input


def _perturbed(rng: np.random.Generator, mask: np.ndarray, strong: bool) -> np.ndarray:
    """The mask grown or shrunk and shifted: what a previous, imperfect prediction looks like."""
    m = mask.astype(np.uint8)
    k = int(rng.integers(1, 12 if strong else 6)) * 2 + 1
    m = cv2.dilate(m, np.ones((k, k), np.uint8)) if rng.random() < 0.5 else cv2.erode(m, np.ones((k, k), np.uint8))
    shift = rng.normal(0, 12 if strong else 4, 2)
    return cv2.warpAffine(m, np.float32([[1, 0, shift[0]], [0, 1, shift[1]]]), m.shape[::-1])


def _fix_region(pred: np.ndarray, gt: np.ndarray, point: np.ndarray) -> np.ndarray:
    """``pred`` with the error region under ``point`` corrected (the effect of that click)."""
    err = (pred != gt).astype(np.uint8)
    _, comp = cv2.connectedComponents(err)
    label = comp[int(point[1]), int(point[0])]
    out = pred.copy()
    if label:
        out[comp == label] = gt[comp == label]
    return out


class CropSampler:
    """Random training crops (SAM-resized frame, one object, P prompts)."""

    def __init__(self, frames: list[Frame], crop: int = 512, prompts: int = 3, seed: int = 0,
                 distractors: float = 0.0, min_area: int = MIN_AREA, fit_large: float = 0.0):
        """``fit_large``: the share of the objects larger than the crop that are shown scaled down to fit it (else
        a crop of their middle); real photos' large objects must be seen whole to learn their extent."""
        self.frames, self.crop, self.prompts, self.distractors = frames, crop, prompts, distractors
        self.fit_large = fit_large
        self.rng = np.random.default_rng(seed)
        self.transform = ResizeLongestSide(1024)
        self.index = [(i, obj) for i, f in enumerate(frames) for obj in segmentable_ids(f.instance, min_area)]
        self.photos = textures.photographs()

    def _paste_distractor(self, img: np.ndarray, obj_mask: np.ndarray) -> np.ndarray:
        """A rescaled copy of the object near it, never on its box (+10 %): the truth stays the object."""
        rng, (h, w) = self.rng, obj_mask.shape
        x0, y0, x1, y1 = corners(obj_mask).astype(int)
        bw, bh = x1 - x0 + 1, y1 - y0 + 1
        scale = rng.uniform(0.6, 1.4)
        pw, ph = max(2, int(bw * scale)), max(2, int(bh * scale))
        patch = cv2.resize(img[y0:y1 + 1, x0:x1 + 1], (pw, ph), interpolation=cv2.INTER_LINEAR)
        keep = cv2.resize(obj_mask[y0:y1 + 1, x0:x1 + 1].astype(np.uint8), (pw, ph), interpolation=cv2.INTER_NEAREST)
        angle, dist = rng.uniform(0, 2 * np.pi), 0.6 * max(bw, bh) + 0.6 * max(pw, ph) + rng.uniform(5, 150)
        px = int(np.clip((x0 + x1) / 2 + dist * np.cos(angle) - pw / 2, 0, w - pw))
        py = int(np.clip((y0 + y1) / 2 + dist * np.sin(angle) - ph / 2, 0, h - ph))
        mx, my = 0.1 * bw + 1, 0.1 * bh + 1
        if px < x1 + mx and px + pw > x0 - mx and py < y1 + my and py + ph > y0 - my:
            return img  # clipping put it on the object's box: no distractor this time
        region = img[py:py + ph, px:px + pw]
        region[keep > 0] = patch[keep > 0] * rng.uniform(0.85, 1.15, 3)
        return img

    def _augment(self, rgb: np.ndarray, obj_mask: np.ndarray) -> np.ndarray:
        rng = self.rng
        img = rgb.astype(np.float32)
        if rng.random() < 0.25:  # the object on a real photograph
            photo = self.photos[int(rng.integers(len(self.photos)))]
            bg = cv2.resize(photo, rgb.shape[1::-1]) * 255
            img = np.where(obj_mask[..., None], img, bg)
        if rng.random() < self.distractors:
            img = self._paste_distractor(img, obj_mask)
        gain = rng.uniform(0.7, 1.3) * rng.uniform(0.85, 1.15, 3)
        img = (img - 128) * rng.uniform(0.75, 1.25) + 128
        img = img * gain
        if rng.random() < 0.3:
            img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.3, 1.2))
        img = img + rng.normal(0, rng.uniform(0, 4), img.shape)
        img = np.clip(img, 0, 255).astype(np.uint8)
        if rng.random() < 0.3:
            _, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(40, 95))])
            img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
        return img

    def sample(self):
        """image (3, S, S) float32, points (P, N, 2), labels (P, N), mask_input (P, 1, S/4, S/4),
        has_mask (P,), gt (P, S, S) bool — all prompts on one object."""
        rng, S = self.rng, self.crop
        fi, obj = self.index[int(rng.integers(len(self.index)))]
        frame = self.frames[fi]
        obj_mask = frame.instance == obj
        rgb = self._augment(frame.rgb, obj_mask)
        h, w = rgb.shape[:2]
        nh, nw = self.transform.resized_size(h, w)
        x0, y0, x1, y1 = corners(obj_mask)
        largest = max(x1 - x0 + 1, y1 - y0 + 1) * nw / w  # the object's size in the resized frame
        if self.fit_large and largest > S - 32 and rng.random() < self.fit_large:
            scale = (S - 32) / largest * rng.uniform(0.6, 1.0)
            nh, nw = max(1, round(nh * scale)), max(1, round(nw * scale))
        big = cv2.resize(rgb, (nw, nh), interpolation=cv2.INTER_LINEAR).astype(np.float32)
        canvas = np.zeros((1024, 1024, 3), np.float32)
        canvas[:nh, :nw] = (big - SAM_MEAN) / SAM_STD
        gt_full = np.zeros((1024, 1024), bool)
        gt_full[:nh, :nw] = cv2.resize(obj_mask.astype(np.uint8), (nw, nh), interpolation=cv2.INTER_NEAREST) > 0
        if not gt_full.any():  # a thin object scaled away
            return self.sample()
        x0, y0, x1, y1 = corners(gt_full)
        cx = int(np.clip(rng.integers(int(x1) - S + 16, int(x0) - 15) if x1 - x0 < S - 32 else (x0 + x1) / 2 - S / 2,
                         0, 1024 - S))
        cy = int(np.clip(rng.integers(int(y1) - S + 16, int(y0) - 15) if y1 - y0 < S - 32 else (y0 + y1) / 2 - S / 2,
                         0, 1024 - S))
        image = canvas[cy:cy + S, cx:cx + S].transpose(2, 0, 1)
        gt = gt_full[cy:cy + S, cx:cx + S]
        prompts = [_random_prompt(rng, gt, S // 4) for _ in range(self.prompts)] if gt.any() else []
        if not prompts:
            return self.sample()
        n = max(len(p[0]) for p in prompts)
        points = np.zeros((self.prompts, n, 2), np.float32)
        labels = np.full((self.prompts, n), -1.0, np.float32)
        mask_input = np.zeros((self.prompts, 1, S // 4, S // 4), np.float32)
        has_mask = np.zeros(self.prompts, np.float32)
        for k, (pts, lab, mi) in enumerate(prompts):
            points[k, :len(pts)], labels[k, :len(lab)] = pts, lab
            if mi is not None:
                mask_input[k, 0], has_mask[k] = mi, 1.0
        return image, points, labels, mask_input, has_mask, np.repeat(gt[None], self.prompts, 0)


class Mixture:
    """Samples from several samplers, each drawn with its weight (generated and real frames in one batch)."""

    def __init__(self, samplers: list[CropSampler], weights: list[float], seed: int = 0):
        self.samplers, self.rng = samplers, np.random.default_rng(seed)
        self.p = np.asarray(weights, np.float64) / np.sum(weights)

    def sample(self):
        return self.samplers[int(self.rng.choice(len(self.samplers), p=self.p))].sample()
