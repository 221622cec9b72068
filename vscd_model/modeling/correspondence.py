"""Stage 2/3: local patch correspondence in a k×k window, soft-argmax warping, and the
patch-level confidence C_sp from the peakiness and entropy of the matching distribution."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F


def window_offsets(k: int, device=None) -> torch.Tensor:
    """(k², 2) integer (dx, dy) offsets, row-major."""
    r = torch.arange(k, device=device) - k // 2
    dy, dx = torch.meshgrid(r, r, indexing="ij")
    return torch.stack([dx.flatten(), dy.flatten()], 1)


def local_correlation(fq: torch.Tensor, fr: torch.Tensor, k: int, temperature: float = 1.0,
                      block: int = 8) -> torch.Tensor:
    """P_patch: (N, k², h, w) softmax over the window of dot products ⟨fq(x), fr(x + δ)⟩.

    Offsets that leave the token grid are excluded (the centre never does, so no row is empty).
    Computed in float32 so that half-precision autocast cannot overflow the masked logits, ``block``
    pairs at a time: the k² passes over a block then stay in the CPU's cache (3× faster than
    passing over all N pairs k² times; the same numbers)."""
    fq, fr = fq.float().contiguous(), fr.float().contiguous()
    N, _, h, w = fq.shape
    p = k // 2
    fr_pad = F.pad(fr, (p, p, p, p))
    offsets = [(dy, dx) for dy in range(k) for dx in range(k)]
    logits = torch.cat([torch.stack([(q * r[:, :, dy:dy + h, dx:dx + w]).sum(1) for dy, dx in offsets], 1)
                        for q, r in zip(fq.split(block), fr_pad.split(block))])
    inside = F.pad(torch.ones(1, 1, h, w, device=fq.device), (p, p, p, p))
    valid = torch.stack([inside[:, 0, dy:dy + h, dx:dx + w] for dy, dx in offsets], 1) > 0
    logits = (logits / temperature).masked_fill(~valid, torch.finfo(logits.dtype).min)
    return torch.softmax(logits, dim=1)


def expected_displacement(P: torch.Tensor, k: int) -> torch.Tensor:
    """Soft-argmax: Σ_i P_i δ_i, (N, 2, h, w) in token units (dx, dy)."""
    return torch.einsum("nkhw,kc->nchw", P, window_offsets(k, P.device).to(P.dtype))


def warp(fr: torch.Tensor, disp: torch.Tensor) -> torch.Tensor:
    """Bilinearly sample fr at x + disp (zeros outside the grid)."""
    N, _, h, w = fr.shape
    ys, xs = torch.meshgrid(torch.arange(h, device=fr.device, dtype=disp.dtype),
                            torch.arange(w, device=fr.device, dtype=disp.dtype), indexing="ij")
    gx = (xs + disp[:, 0]) / max(w - 1, 1) * 2 - 1
    gy = (ys + disp[:, 1]) / max(h - 1, 1) * 2 - 1
    grid = torch.stack([gx, gy], -1)
    warped = F.grid_sample(fr.float(), grid.float(), mode="bilinear", padding_mode="zeros", align_corners=True)
    return warped.to(fr.dtype)


def coarse_displacement(fq: torch.Tensor, fr: torch.Tensor, k: int, levels: int, temperature: float) -> torch.Tensor:
    """An initial displacement from the same k×k soft-argmax on 2^levels-pooled tokens, coarse to
    fine, so the final window reaches (k//2)·(2^(levels+1) − 1) tokens instead of k//2 (an
    extension: the paper has one level). Returns (N, 2, h, w) in token units."""
    disp = torch.zeros(fq.shape[0], 2, *fq.shape[-2:], device=fq.device)
    for level in range(levels, 0, -1):
        s = 2 ** level
        size = (max(1, fq.shape[-2] // s), max(1, fq.shape[-1] // s))
        q = F.adaptive_avg_pool2d(fq.float(), size)
        r = F.adaptive_avg_pool2d(warp(fr, disp).float(), size)
        step = expected_displacement(local_correlation(q, r, k, temperature), k)
        disp = disp + F.interpolate(step, size=fq.shape[-2:], mode="bilinear", align_corners=False) * s
    return disp


def patch_confidence(P: torch.Tensor, c_peak: float = 1.0, c_entropy: float = 1.0) -> torch.Tensor:
    """C_sp = c_p · max_i P_i + c · (1 − H(P) / log k²), (N, 1, h, w)."""
    P = P.float()
    peak = P.max(1, keepdim=True).values
    entropy = -(P * torch.log(P.clamp_min(1e-12))).sum(1, keepdim=True) / math.log(P.shape[1])
    return c_peak * peak + c_entropy * (1 - entropy)


def standardise(images: torch.Tensor, eps: float = 1e-3) -> torch.Tensor:
    """Per-frame, per-channel zero mean and unit variance: a global gain and offset of a video's
    lighting cancels out of a difference of standardised frames."""
    images = images.float()
    mean = images.mean((2, 3), keepdim=True)
    return (images - mean) / (images.std((2, 3), keepdim=True) + eps)


def pixel_residual(query_images: torch.Tensor, ref_images: torch.Tensor, flow: torch.Tensor, weight: torch.Tensor,
                   query_index: torch.Tensor, ref_index: torch.Tensor, eps: float, scale: int = 1) -> torch.Tensor:
    """The flow carried to pixels (an extension): each candidate's reference frame is warped onto
    its query frame by its pixel flow (N, 2, S/scale, S/scale: the frames are average-pooled by
    ``scale`` first), |standardised query − standardised warped reference| is fused over the
    candidates with their fusion weights (token grid, upsampled), pixels the warp leaves empty
    excluded. Returns (T_q, 4, S, S) (upsampled from S/scale): the residual's 3 channels and the
    share of the fusion weight that covered the pixel."""
    size = query_images.shape[-2:]
    used, inverse = torch.unique(ref_index, return_inverse=True)  # pool and standardise each reference frame once
    query, ref = query_images.float(), ref_images[used].float()
    if scale > 1:
        query, ref = F.avg_pool2d(query, scale), F.avg_pool2d(ref, scale)
    ref = standardise(ref)[inverse]
    warped = warp(torch.cat([ref, torch.ones_like(ref[:, :1])], 1), flow)  # one sampling pass: pixels, coverage
    residual, covered = (standardise(query)[query_index] - warped[:, :-1]).abs(), warped[:, -1:]
    w = F.interpolate(weight.float(), size=query.shape[-2:], mode="bilinear", align_corners=False)
    n = len(query_images)
    out = torch.cat([fuse(residual, w * covered, query_index, n, eps), fuse(covered, w, query_index, n, eps)], 1)
    return out if scale == 1 else F.interpolate(out, size=size, mode="bilinear", align_corners=False)


def to_pixels(disp: torch.Tensor, size, stride: int) -> torch.Tensor:
    """A token-grid flow (token units) as a pixel flow at ``size`` (bilinear)."""
    return F.interpolate(disp.float(), size=size, mode="bilinear", align_corners=False) * stride


def to_tokens(flow: torch.Tensor, stride: int) -> torch.Tensor:
    """A pixel flow as a token-grid flow (token units): the mean over each token's pixels."""
    return F.avg_pool2d(flow.float(), stride) / stride


def fuse(features: torch.Tensor, weight: torch.Tensor, query_index: torch.Tensor, n: int, eps: float) -> torch.Tensor:
    """F_t = Σ_s w_ts F_ts / (Σ_s w_ts + ε) over the candidates of each query frame t."""
    num = torch.zeros(n, *features.shape[1:], device=features.device).index_add(0, query_index, weight * features)
    den = torch.zeros(n, *weight.shape[1:], device=features.device).index_add(0, query_index, weight)
    return num / (den + eps)
