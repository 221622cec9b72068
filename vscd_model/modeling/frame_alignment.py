"""Stage 1: frame descriptors with an alignment token, the similarity grid, soft matching.

``v_t = AvgPool(E_t) + AT(E_t)``: a learnable token attends once (one layer, 8 heads) to the
frame's patch tokens. ``A = S + h(S)`` refines the cosine grid with a residual conv head whose
last layer starts at zero (so training starts from plain cosine matching); ``P = softmax(A/τ_f)``
row-wise is the soft matching and the frame-level confidence C_f.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class AlignmentToken(nn.Module):
    def __init__(self, dim: int, heads: int = 8):
        super().__init__()
        self.token = nn.Parameter(torch.zeros(1, 1, dim))
        nn.init.normal_(self.token, std=0.02)
        self.norm = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """(T, N, D) patch tokens → (T, D) updated token embeddings."""
        kv = self.norm(tokens)
        out, _ = self.attn(self.token.expand(tokens.shape[0], -1, -1), kv, kv, need_weights=False)
        return out[:, 0]


class FrameAlignment(nn.Module):
    def __init__(self, dim: int, heads: int = 8, temperature: float = 0.5):
        super().__init__()
        self.temperature = temperature
        self.token = AlignmentToken(dim, heads)
        self.refine = nn.Sequential(nn.Conv2d(1, 16, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(16, 1, 1))
        nn.init.zeros_(self.refine[2].weight)
        nn.init.zeros_(self.refine[2].bias)

    def descriptors(self, features: torch.Tensor, use_token: bool = True) -> torch.Tensor:
        """(T, D, h, w) patch tokens → (T, D) frame vectors (mean pooling only without the token)."""
        tokens = features.flatten(2).transpose(1, 2)
        v = tokens.mean(1)
        return v + self.token(tokens) if use_token else v

    def forward(self, v_query: torch.Tensor, v_ref: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Alignment logits A and soft matching P, both (T_q, T_r)."""
        S = F.normalize(v_query.float(), dim=1) @ F.normalize(v_ref.float(), dim=1).T
        A = S + self.refine(S[None, None])[0, 0]
        return A, torch.softmax(A / self.temperature, dim=1)
