"""The image-based single-reference baseline (how the paper adapts image SCD methods to VSCD).

Per query keyframe: the top-1 reference keyframe by global descriptor (VLAD of RootSIFT, the
annotator's retrieval), a whole-frame homography from matched RootSIFT features (MAGSAC++, the
annotator's degeneracy checks), then a lighting-robust difference (``difference``): local NCC
of textured grey windows and the residual of a global affine colour fit; threshold, opening,
small regions removed.
Frames whose warp is unreliable predict no change. The threshold is tuned on validation pairs.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from annotator.matching import features, match, retrieval
from annotator.matching.features import FeatureSet
from annotator.warps.homography import global_warp, warp_image, warp_mask
from vscd_model.postprocess import remove_small_regions

confs = {"default": {"window": 9, "texture_std": 6.0, "threshold": 1.0, "min_area": 0.002, "open_px": 5,
                     "residual_sigmas": 6.0, "features": features.confs["rootsift"],
                     "retrieval": retrieval.confs["vlad64"], "match": match.confs["mnn-ratio"]}}


@dataclass
class BaselineFrame:
    mask: np.ndarray
    score: np.ndarray   # per-pixel difference in [0, 1+]
    reference: int      # position of the matched reference keyframe
    reason: str


def _feature_set(feats: list[tuple[np.ndarray, np.ndarray]]) -> FeatureSet:
    offsets = np.cumsum([0] + [len(k) for k, _ in feats])
    kps = np.concatenate([k for k, _ in feats]) if feats else np.zeros((0, 2), np.float32)
    desc = np.concatenate([d for _, d in feats]) if feats else np.zeros((0, 128), np.float32)
    return FeatureSet(None, {}, kps, desc, offsets)


def difference(query: np.ndarray, warped: np.ndarray, valid: np.ndarray, conf: dict) -> np.ndarray:
    """Lighting-robust per-pixel change score of two aligned RGB images (about 1 = a clear change).

    Structure: 1 − NCC of local grey windows where both are textured (unrelated content ≈ 1).
    Appearance: the residual of a global per-channel affine colour fit (gain and offset: exposure,
    white balance, lighting level) of the local means, in robust std. deviations / ``residual_sigmas``."""
    w = (conf["window"], conf["window"])
    q = cv2.cvtColor(query, cv2.COLOR_RGB2GRAY).astype(np.float32)
    r = cv2.cvtColor(warped, cv2.COLOR_RGB2GRAY).astype(np.float32)
    mq, mr = cv2.blur(q, w), cv2.blur(r, w)
    sq = np.sqrt(np.maximum(cv2.blur(q * q, w) - mq * mq, 0))
    sr = np.sqrt(np.maximum(cv2.blur(r * r, w) - mr * mr, 0))
    ncc = (cv2.blur(q * r, w) - mq * mr) / (sq * sr + 1e-3)
    textured = np.minimum(sq, sr) > conf["texture_std"]
    structural = np.where(textured, 1 - ncc, 0)
    cq, cr = cv2.blur(query.astype(np.float32), w), cv2.blur(warped.astype(np.float32), w)
    residual = np.zeros(q.shape, np.float32)
    if valid.sum() > 16:
        for c in range(3):
            x, y = cr[..., c][valid], cq[..., c][valid]
            a, b = np.polyfit(x, y, 1)
            res = cq[..., c] - (a * cr[..., c] + b)
            scale = 1.4826 * np.median(np.abs(res[valid])) + 1.0
            residual = np.maximum(residual, np.abs(res) / scale)
    score = np.maximum(structural, residual / conf["residual_sigmas"])
    return np.where(valid, score, 0)


class ImageDifferenceBaseline:
    def __init__(self, conf: dict | None = None):
        self.conf = dict(confs["default"], **(conf or {}))

    def predict(self, ref_frames: list[np.ndarray], query_frames: list[np.ndarray]) -> list[BaselineFrame]:
        conf, fconf = self.conf, self.conf["features"]
        ref_f = [features.extract(fconf, f) for f in ref_frames]
        q_f = [features.extract(fconf, f) for f in query_frames]
        sets = [_feature_set(ref_f), _feature_set(q_f)]
        vocab = retrieval.Vocabulary.learn(conf["retrieval"], sets)
        g_ref, g_q = (retrieval.global_descriptors(vocab, s) for s in sets)
        top1, _ = retrieval.top_k(g_q, g_ref, 1)
        H, W = query_frames[0].shape[:2]
        out = []
        for t, q in enumerate(query_frames):
            s = int(top1[t, 0])
            (kr, dr), (kq, dq) = ref_f[s], q_f[t]
            m = match.match_descriptors(conf["match"], dr, dq)
            warp = global_warp(kr, kq, m, (W, H))
            if not warp.reliable:
                out.append(BaselineFrame(np.zeros((H, W), bool), np.zeros((H, W), np.float32), s, warp.reason))
                continue
            warped = warp_image(warp.H, ref_frames[s], (W, H))
            valid = warp_mask(warp.H, np.ones((H, W), bool), (W, H))
            valid = cv2.erode(valid.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
            score = difference(q, warped, valid, conf)
            out.append(BaselineFrame(self.threshold(score, conf["threshold"]), score, s, warp.reason))
        return out

    def threshold(self, score: np.ndarray, threshold: float, min_area: float | None = None) -> np.ndarray:
        conf = self.conf
        mask = (score > threshold).astype(np.uint8)
        k = np.ones((conf["open_px"], conf["open_px"]), np.uint8)
        min_area = conf["min_area"] if min_area is None else min_area
        return remove_small_regions(cv2.morphologyEx(mask, cv2.MORPH_OPEN, k), min_area)
