"""A small CNN image encoder that honours SAM v1's embedding contract: (B, 3, S, S) normalised
→ (B, 256, S/16, S/16). 128 channels carry stride-16 context; the other 128 carry stride-4
detail features folded in space-to-depth (8 channels × 4 × 4), which the mask decoder unfolds
to draw sharp boundaries through the standard single-tensor interface."""

import torch
from torch import nn

SEMANTIC_CHANNELS = 128
DETAIL_CHANNELS = 8  # × 16 after space-to-depth = 128


def conv_bn(cin: int, cout: int, k: int = 3, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    pad = dilation * (k // 2) if k % 2 else 0  # even kernels are patchifying (k == stride)
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, padding=pad, dilation=dilation, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class Residual(nn.Module):
    def __init__(self, channels: int, dilation: int = 1):
        super().__init__()
        self.body = nn.Sequential(conv_bn(channels, channels, dilation=dilation),
                                  nn.Conv2d(channels, channels, 3, padding=dilation, dilation=dilation, bias=False),
                                  nn.BatchNorm2d(channels))

    def forward(self, x):
        return torch.relu(x + self.body(x))


DILATIONS = (1, 2, 4, 8, 1, 2, 4, 8)  # of the stride-16 residual blocks, in order


class ImageEncoder(nn.Module):
    """``widths``: channels at strides 4, 8 and 16; ``blocks``: residual blocks at stride 16 (dilated
    1, 2, 4, 8, …: the context grows without losing resolution)."""

    def __init__(self, widths: tuple[int, int, int] = (16, 32, 64), blocks: int = 3):
        super().__init__()
        c4, c8, c16 = widths
        self.stem = nn.Sequential(conv_bn(3, c4, k=4, stride=4), conv_bn(c4, c4))  # stride 4
        self.detail = nn.Conv2d(c4, DETAIL_CHANNELS, 3, padding=1)
        self.down = nn.Sequential(conv_bn(c4, c8, stride=2), Residual(c8),  # stride 8
                                  conv_bn(c8, c16, stride=2), *(Residual(c16, d) for d in DILATIONS[:blocks]))  # 16
        self.head = nn.Conv2d(c16, SEMANTIC_CHANNELS, 1)

    def features(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(semantic (B, 128, S/16, S/16), detail folded to (B, 128, S/16, S/16))."""
        s4 = self.stem(x)
        return self.head(self.down(s4)), nn.functional.pixel_unshuffle(self.detail(s4), 4)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat(self.features(x), 1)
