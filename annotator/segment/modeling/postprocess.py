"""SAM v1's in-graph mask post-processing (as in segment-anything's ONNX export), in torch so
that it traces into an ONNX graph whose output size follows ``orig_im_size``."""

import torch
import torch.nn.functional as F


def resize_longest_image_size(input_image_size: torch.Tensor, longest_side: int) -> torch.Tensor:
    size = input_image_size.to(torch.float32)
    scale = longest_side / torch.max(size)
    return torch.floor(scale * size + 0.5).to(torch.int64)


def mask_postprocessing(masks: torch.Tensor, orig_im_size: torch.Tensor, img_size: int = 1024) -> torch.Tensor:
    """(B, K, 256, 256) logits over the padded square → (B, K, H, W) over the original image."""
    masks = F.interpolate(masks, size=(img_size, img_size), mode="bilinear", align_corners=False)
    prepadded = resize_longest_image_size(orig_im_size, img_size)
    masks = masks[..., : prepadded[0], : prepadded[1]]
    hw = orig_im_size.to(torch.int64)
    return F.interpolate(masks, size=(hw[0], hw[1]), mode="bilinear", align_corners=False)
