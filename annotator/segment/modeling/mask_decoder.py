"""Mask decoder: image embedding + dense prompt maps → 4 low-res mask logits (index 0 the
single-mask output, 1–3 the multimask outputs, as SAM) and their predicted IoU."""

import torch
import torch.nn.functional as F
from torch import nn

from annotator.segment.modeling.image_encoder import DETAIL_CHANNELS, SEMANTIC_CHANNELS, Residual, conv_bn
from annotator.segment.modeling.prompt_encoder import PROMPT_CHANNELS

NUM_MASKS = 4


class MaskDecoder(nn.Module):
    def __init__(self, width: int = 48, fine: int = 12):
        super().__init__()
        self.reduce = nn.Conv2d(SEMANTIC_CHANNELS, width, 1)
        self.fuse = conv_bn(width + PROMPT_CHANNELS, width)
        self.context = nn.Sequential(Residual(width, 1), Residual(width, 2), Residual(width, 4))
        self.iou_head = nn.Sequential(nn.Linear(2 * width, 64), nn.ReLU(inplace=True), nn.Linear(64, NUM_MASKS))
        self.lift = nn.Conv2d(width, fine, 1)
        self.refine = nn.Sequential(conv_bn(fine + DETAIL_CHANNELS + PROMPT_CHANNELS, fine), conv_bn(fine, fine),
                                    nn.Conv2d(fine, NUM_MASKS, 1))

    def forward(self, embedding: torch.Tensor, coarse_prompt: torch.Tensor, fine_prompt: torch.Tensor):
        """embedding (B, 256, h, w), prompts (B, 6, h, w) and (B, 6, 4h, 4w) → logits (B, 4, 4h, 4w), iou (B, 4)."""
        semantic = embedding[:, :SEMANTIC_CHANNELS]
        detail = F.pixel_shuffle(embedding[:, SEMANTIC_CHANNELS:], 4)
        x = self.context(self.fuse(torch.cat([self.reduce(semantic), coarse_prompt], 1)))
        pooled = torch.cat([x.mean((2, 3)), x.amax((2, 3))], 1)
        iou = torch.sigmoid(self.iou_head(pooled))
        up = F.interpolate(self.lift(x), scale_factor=4, mode="bilinear", align_corners=False)
        logits = self.refine(torch.cat([up, detail, fine_prompt], 1))
        return logits, iou
