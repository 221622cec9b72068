"""Dense prompt maps: clicks, the box and a previous mask rendered on the decoder's grids.

Point coordinates are pixel positions in the encoder's input frame (SAM v1: the resized,
padded 1024² image); labels 1 positive, 0 negative, 2 / 3 box corners, -1 padding. Rendering
prompts as maps (instead of SAM's token attention) keeps the decoder convolutional, so it can be
trained on crops and run on the full 64² grid."""

import torch
import torch.nn.functional as F
from torch import nn

PROMPT_CHANNELS = 6  # positive, negative, box inside, box u, box v, previous mask


class PromptEncoder(nn.Module):
    def __init__(self, click_sigma: float = 12.0, box_softness: float = 3.0):
        super().__init__()
        self.click_sigma, self.box_softness = click_sigma, box_softness

    def forward(self, points: torch.Tensor, labels: torch.Tensor, mask_input: torch.Tensor, has_mask: torch.Tensor,
                grid_h: int, grid_w: int, stride: int) -> torch.Tensor:
        """(B, N, 2), (B, N), (B, 1, M, M), (B,) → (B, 6, grid_h, grid_w) maps."""
        ys = (torch.arange(grid_h, dtype=torch.float32) * stride + (stride - 1) / 2)[None, :, None]
        xs = (torch.arange(grid_w, dtype=torch.float32) * stride + (stride - 1) / 2)[None, None, :]
        px, py = points[..., 0], points[..., 1]  # (B, N)
        d2 = (xs[:, None] - px[..., None, None]) ** 2 + (ys[:, None] - py[..., None, None]) ** 2  # (B, N, h, w)
        sigma = max(self.click_sigma, stride / 2)
        g = torch.exp(-d2 / (2 * sigma**2))
        pos = (g * (labels == 1).to(g.dtype)[..., None, None]).amax(1)
        neg = (g * (labels == 0).to(g.dtype)[..., None, None]).amax(1)
        is_tl, is_br = (labels == 2).to(g.dtype), (labels == 3).to(g.dtype)
        has_box = is_tl.amax(1)  # (B,)
        x0 = (px * is_tl).sum(1) / is_tl.sum(1).clamp(min=1)
        y0 = (py * is_tl).sum(1) / is_tl.sum(1).clamp(min=1)
        x1 = (px * is_br).sum(1) / is_br.sum(1).clamp(min=1)
        y1 = (py * is_br).sum(1) / is_br.sum(1).clamp(min=1)
        x0, y0, x1, y1 = (v[:, None, None] for v in (x0, y0, x1, y1))
        t = self.box_softness
        inside = (torch.sigmoid((xs - x0) / t) * torch.sigmoid((x1 - xs) / t)
                  * torch.sigmoid((ys - y0) / t) * torch.sigmoid((y1 - ys) / t)) * has_box[:, None, None]
        u = ((xs - x0) / (x1 - x0).clamp(min=1.0)).clamp(-0.5, 1.5) * inside
        v = ((ys - y0) / (y1 - y0).clamp(min=1.0)).clamp(-0.5, 1.5) * inside
        mask = torch.sigmoid(F.interpolate(mask_input, size=(grid_h, grid_w), mode="bilinear", align_corners=False))
        mask = mask[:, 0] * has_mask[:, None, None]
        return torch.stack([pos, neg, inside, u, v, mask], 1)
