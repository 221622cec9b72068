"""Stage 2: the per-candidate change feature g_φ(E_q, E_r^w) on the token grid."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class ChangeHead(nn.Module):
    """Shared 1×1 reduction of both feature maps, then [F_q, F_r, cos, F_r − F_q] → two 3×3 convs."""

    def __init__(self, dim: int, reduced: int = 32, out: int = 64):
        super().__init__()
        self.reduce = nn.Conv2d(dim, reduced, 1)
        self.fuse = nn.Sequential(nn.Conv2d(3 * reduced + 1, out, 3, padding=1), nn.ReLU(inplace=True),
                                  nn.Conv2d(out, out, 3, padding=1), nn.ReLU(inplace=True))

    def forward(self, eq: torch.Tensor, er_warped: torch.Tensor) -> torch.Tensor:
        cos = F.cosine_similarity(eq.float(), er_warped.float(), dim=1, eps=1e-6)[:, None].to(eq.dtype)
        fq, fr = self.reduce(eq), self.reduce(er_warped)
        return self.fuse(torch.cat([fq, fr, cos, fr - fq], 1))
