"""Stage 3: query-guided decoding of the fused change feature to a full-resolution logit map.

Progressive ×2 upsampling from the token grid; the guide image (the query RGB frame, plus with
``pixel_residual`` the flow-warped reference residual) is projected to 16 channels and injected
at 1/4 and full resolution (the paper's 256 and 1024 stages at 1024² input)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class QueryGuidedDecoder(nn.Module):
    def __init__(self, in_channels: int, stride: int, widths: tuple[int, ...] | None = None, rgb_channels: int = 16,
                 guide_channels: int = 3):
        super().__init__()
        steps = int(round(math.log2(stride)))
        if 2 ** steps != stride or steps < 3:
            raise ValueError(f"token stride must be a power of two >= 8, got {stride}")
        widths = widths or tuple(max(16, in_channels // 2 ** (i + 1)) for i in range(steps))
        if len(widths) != steps:
            raise ValueError(f"decoder_widths needs one width per ×2 step: {steps} for token stride {stride}, "
                             f"got {list(widths)}")
        self.guide_channels = guide_channels
        self.inject = {steps - 2, steps}  # after upsampling to 1/4 and to full resolution
        self.rgb = nn.ModuleDict({str(i): nn.Sequential(nn.Conv2d(guide_channels, rgb_channels, 3, padding=1),
                                                        nn.ReLU(inplace=True))
                                  for i in self.inject})
        blocks, c = [], in_channels
        for i in range(steps):
            cin = c + (rgb_channels if i + 1 in self.inject else 0)
            blocks.append(nn.Sequential(nn.Conv2d(cin, widths[i], 3, padding=1), nn.ReLU(inplace=True)))
            c = widths[i]
        self.blocks = nn.ModuleList(blocks)
        self.out = nn.Conv2d(c, 1, 1)

    def forward(self, fused: torch.Tensor, guide: torch.Tensor) -> torch.Tensor:
        x = fused
        for i, block in enumerate(self.blocks):
            x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)
            if i + 1 in self.inject:
                scale = 2 ** (len(self.blocks) - i - 1)
                rgb = guide if scale == 1 else F.avg_pool2d(guide, scale)
                x = torch.cat([x, self.rgb[str(i + 1)](rgb.to(x.dtype))], 1)
            x = block(x)
        return self.out(x)
