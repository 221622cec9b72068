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


def local_correlation(fq: torch.Tensor, fr: torch.Tensor, k: int, temperature: float = 1.0) -> torch.Tensor:
    """P_patch: (N, k², h, w) softmax over the window of dot products ⟨fq(x), fr(x + δ)⟩.

    Offsets that leave the token grid are excluded (the centre never does, so no row is empty).
    Computed in float32 so that half-precision autocast cannot overflow the masked logits."""
    fq, fr = fq.float(), fr.float()
    N, _, h, w = fq.shape
    p = k // 2
    fr_pad = F.pad(fr, (p, p, p, p))
    inside = F.pad(torch.ones(1, 1, h, w, device=fq.device), (p, p, p, p))
    logits, valid = [], []
    for dy in range(k):
        for dx in range(k):
            logits.append((fq * fr_pad[:, :, dy:dy + h, dx:dx + w]).sum(1))
            valid.append(inside[:, 0, dy:dy + h, dx:dx + w])
    logits = torch.stack(logits, 1) / temperature
    valid = torch.stack(valid, 1) > 0
    logits = logits.masked_fill(~valid, torch.finfo(logits.dtype).min)
    return torch.softmax(logits, dim=1)


def soft_argmax_warp(fr: torch.Tensor, P: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Reference features bilinearly sampled at x + E[δ]; returns (warped, displacement (N, 2, h, w))."""
    N, _, h, w = fr.shape
    offsets = window_offsets(k, fr.device).to(P.dtype)
    disp = torch.einsum("nkhw,kc->nchw", P, offsets)
    ys, xs = torch.meshgrid(torch.arange(h, device=fr.device, dtype=P.dtype),
                            torch.arange(w, device=fr.device, dtype=P.dtype), indexing="ij")
    gx = (xs + disp[:, 0]) / max(w - 1, 1) * 2 - 1
    gy = (ys + disp[:, 1]) / max(h - 1, 1) * 2 - 1
    grid = torch.stack([gx, gy], -1)
    warped = F.grid_sample(fr.float(), grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return warped.to(fr.dtype), disp


def patch_confidence(P: torch.Tensor, c_peak: float = 1.0, c_entropy: float = 1.0) -> torch.Tensor:
    """C_sp = c_p · max_i P_i + c · (1 − H(P) / log k²), (N, 1, h, w)."""
    P = P.float()
    peak = P.max(1, keepdim=True).values
    entropy = -(P * torch.log(P.clamp_min(1e-12))).sum(1, keepdim=True) / math.log(P.shape[1])
    return c_peak * peak + c_entropy * (1 - entropy)
