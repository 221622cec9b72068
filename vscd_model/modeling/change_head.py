"""Stage 2: the per-candidate change feature g_φ(E_q, E_r^w) on the token grid."""

from __future__ import annotations

import torch
from torch import nn


def cosine(a: torch.Tensor, b: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """(N, 1, h, w) cosine similarity over the channels: F.cosine_similarity's value, written out as
    sums because that function is 3-5× slower on CPU at these sizes. The clamp comes before the
    square root, so that a zero vector (a token warped from outside the frame) has a finite gradient."""
    norms = (a.square().sum(1, keepdim=True) * b.square().sum(1, keepdim=True)).clamp_min(eps * eps).sqrt()
    return (a * b).sum(1, keepdim=True) / norms


class ChangeHead(nn.Module):
    """Shared 1×1 reduction of both feature maps, then [F_q, F_r, cos, F_r − F_q] → two 3×3 convs."""

    def __init__(self, dim: int, reduced: int = 32, out: int = 64):
        super().__init__()
        self.reduce = nn.Conv2d(dim, reduced, 1)
        self.fuse = nn.Sequential(nn.Conv2d(3 * reduced + 1, out, 3, padding=1), nn.ReLU(inplace=True),
                                  nn.Conv2d(out, out, 3, padding=1), nn.ReLU(inplace=True))

    def forward(self, eq: torch.Tensor, er_warped: torch.Tensor) -> torch.Tensor:
        cos = cosine(eq.float(), er_warped.float()).to(eq.dtype)
        fq, fr = self.reduce(eq), self.reduce(er_warped)
        return self.fuse(torch.cat([fq, fr, cos, fr - fq], 1))
