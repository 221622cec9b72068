"""The bundled frame encoder: a small residual CNN producing 1/8-resolution patch tokens.

It stands in for SAM ViT-B on this CPU-only project: trained with VSCDNet from scratch on
generated pairs (the paper freezes a pretrained ViT; no pretrained weights may be downloaded
here). A 1/16 context branch widens the receptive field for frame descriptors and matching.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def _conv(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class _Residual(nn.Module):
    def __init__(self, c: int):
        super().__init__()
        self.body = nn.Sequential(nn.Conv2d(c, c, 3, 1, 1, bias=False), nn.BatchNorm2d(c), nn.ReLU(inplace=True),
                                  nn.Conv2d(c, c, 3, 1, 1, bias=False), nn.BatchNorm2d(c))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(x + self.body(x))


class SmallConvEncoder(nn.Module):
    """(B, 3, S, S) normalised images → (B, embed_dim, S/8, S/8) patch tokens."""

    stride = 8
    frozen = False

    def __init__(self, embed_dim: int = 96, widths: tuple[int, int, int] = (24, 48, 64), input_size: int = 256):
        super().__init__()
        w1, w2, w3 = widths
        self.embed_dim, self.input_size = embed_dim, input_size
        self.stem = nn.Sequential(_conv(3, w1, 2), _conv(w1, w1))
        self.down2 = nn.Sequential(_conv(w1, w2, 2), _Residual(w2))
        self.down3 = nn.Sequential(_conv(w2, w3, 2), _Residual(w3), _Residual(w3))
        self.context = nn.Sequential(_conv(w3, embed_dim, 2), _Residual(embed_dim))
        self.proj = nn.Conv2d(w3, embed_dim, 1)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = self.down3(self.down2(self.stem(images)))
        ctx = F.interpolate(self.context(x), size=x.shape[-2:], mode="bilinear", align_corners=False)
        return self.proj(x) + ctx
