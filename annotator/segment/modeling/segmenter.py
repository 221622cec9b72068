"""The bundled promptable segmenter: encoder + prompt maps + decoder."""

from dataclasses import dataclass

import torch
from torch import nn

from annotator.segment.modeling.image_encoder import ImageEncoder
from annotator.segment.modeling.mask_decoder import MaskDecoder
from annotator.segment.modeling.prompt_encoder import PromptEncoder

EMBED_STRIDE, MASK_STRIDE = 16, 4


@dataclass(frozen=True)
class Architecture:
    """The sizes that training chooses (inference reads the exported ONNX graphs, not these)."""

    encoder_widths: tuple[int, int, int] = (16, 32, 64)
    encoder_blocks: int = 3
    decoder_width: int = 48
    decoder_fine: int = 12


class PromptableSegmenter(nn.Module):
    def __init__(self, arch: Architecture = Architecture()):
        super().__init__()
        self.image_encoder = ImageEncoder(tuple(arch.encoder_widths), arch.encoder_blocks)
        self.prompt_encoder = PromptEncoder()
        self.mask_decoder = MaskDecoder(arch.decoder_width, arch.decoder_fine)

    def decode(self, embedding: torch.Tensor, points: torch.Tensor, labels: torch.Tensor,
               mask_input: torch.Tensor, has_mask: torch.Tensor):
        """Prompts against embeddings (one per prompt) → low-res logits (B, 4, 4h, 4w), iou (B, 4)."""
        h, w = embedding.shape[-2:]
        coarse = self.prompt_encoder(points, labels, mask_input, has_mask, h, w, EMBED_STRIDE)
        fine = self.prompt_encoder(points, labels, mask_input, has_mask, 4 * h, 4 * w, MASK_STRIDE)
        return self.mask_decoder(embedding, coarse, fine)
