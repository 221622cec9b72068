"""Tiny ONNX graphs with exactly the tensor names, shapes and dtypes of the SAM v1 and SAM2
exports, whose outputs make the adapters' pre- and post-processing checkable by number:
encoders average-pool the normalised input; decoders draw a blob at the first real point."""

from __future__ import annotations

import warnings
from pathlib import Path

import torch
import torch.nn.functional as F

from annotator.segment.modeling.postprocess import mask_postprocessing

IOU = (0.1, 0.5, 0.9, 0.3)  # multimask selection must pick index 2 of 1..3


def _blob(points: torch.Tensor, labels: torch.Tensor, scale: float, size: int = 256, sigma: float = 4.0):
    """(B, 1, size, size) logits: a positive blob at the first non-padding point (coords × scale)."""
    real = (labels >= 0).to(torch.float32)  # (B, N)
    first = torch.argmax(real, dim=1)  # index of the first real point
    p = torch.gather(points, 1, first[:, None, None].expand(-1, 1, 2))[:, 0] * scale  # (B, 2)
    ys = torch.arange(size, dtype=torch.float32)[None, :, None]
    xs = torch.arange(size, dtype=torch.float32)[None, None, :]
    d2 = (xs - p[:, 0, None, None] + 0.5) ** 2 + (ys - p[:, 1, None, None] + 0.5) ** 2
    return (20 * torch.exp(-d2 / (2 * sigma**2)) - 10)[:, None]


class Sam1Encoder(torch.nn.Module):
    def forward(self, x):  # [1,3,1024,1024] → [1,256,64,64]
        pooled = F.avg_pool2d(x, 16)
        return pooled.repeat(1, 86, 1, 1)[:, :256]


class Sam1PreprocessEncoder(torch.nn.Module):
    def forward(self, input_image):  # [H,W,3] float 0..255 → [1,256,64,64] filled with its mean
        return input_image.mean().reshape(1, 1, 1, 1).expand(1, 256, 64, 64) + 0.0


class Sam1Decoder(torch.nn.Module):
    def __init__(self, k: int = 4):
        super().__init__()
        self.k = k

    def forward(self, image_embeddings, point_coords, point_labels, mask_input, has_mask_input, orig_im_size):
        low = _blob(point_coords, point_labels, 256 / 1024) + has_mask_input[:, None, None, None] * mask_input
        low = low + 0.0 * image_embeddings.mean()
        low = low.repeat(1, self.k, 1, 1)
        masks = mask_postprocessing(low, orig_im_size)
        iou = torch.tensor([IOU[: self.k]], dtype=torch.float32) + 0.0 * low.mean()
        return masks, iou, low


class Sam2Encoder(torch.nn.Module):
    def forward(self, image):
        return (F.avg_pool2d(image, 4).repeat(1, 11, 1, 1)[:, :32], F.avg_pool2d(image, 8).repeat(1, 22, 1, 1)[:, :64],
                F.avg_pool2d(image, 16).repeat(1, 86, 1, 1)[:, :256])


class Sam2Decoder(torch.nn.Module):
    def forward(self, image_embed, high_res_feats_0, high_res_feats_1, point_coords, point_labels, mask_input,
                has_mask_input):
        low = _blob(point_coords, point_labels, 256 / 1024) + has_mask_input[:, None, None, None] * mask_input
        low = low + 0.0 * (image_embed.mean() + high_res_feats_0.mean() + high_res_feats_1.mean())
        iou = torch.tensor([IOU[1:]], dtype=torch.float32).expand(low.shape[0], 3) + 0.0 * low.mean()
        return low.repeat(1, 3, 1, 1), iou


def export(module, args, path: Path, inputs, outputs, dynamic=None):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(module, args, str(path), input_names=inputs, output_names=outputs,
                          dynamic_axes=dynamic or {}, opset_version=17, dynamo=False)
    return path


def sam1(folder: Path, preprocess: bool = False, k: int = 4, encoder_input: str = "images") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    if preprocess:
        export(Sam1PreprocessEncoder(), (torch.rand(683, 1024, 3),), folder / "sam_encoder.onnx", ["input_image"],
               ["image_embeddings"], {"input_image": {0: "h", 1: "w"}})
    else:
        export(Sam1Encoder(), (torch.rand(1, 3, 1024, 1024),), folder / "sam_encoder.onnx", [encoder_input],
               ["image_embeddings"])
    args = (torch.rand(1, 256, 64, 64), torch.rand(1, 2, 2) * 100, torch.tensor([[1.0, -1.0]]),
            torch.zeros(1, 1, 256, 256), torch.zeros(1), torch.tensor([200.0, 300.0]))
    export(Sam1Decoder(k), args, folder / "sam_decoder.onnx",
           ["image_embeddings", "point_coords", "point_labels", "mask_input", "has_mask_input", "orig_im_size"],
           ["masks", "iou_predictions", "low_res_masks"],
           {"point_coords": {1: "n"}, "point_labels": {1: "n"}, "masks": {2: "h", 3: "w"}})
    return folder


def sam2(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    export(Sam2Encoder(), (torch.rand(1, 3, 1024, 1024),), folder / "sam2_encoder.onnx", ["image"],
           ["high_res_feats_0", "high_res_feats_1", "image_embed"])
    args = (torch.rand(1, 256, 64, 64), torch.rand(1, 32, 256, 256), torch.rand(1, 64, 128, 128),
            torch.rand(1, 2, 2) * 100, torch.tensor([[1.0, -1.0]]), torch.zeros(1, 1, 256, 256), torch.zeros(1))
    export(Sam2Decoder(), args, folder / "sam2_decoder.onnx",
           ["image_embed", "high_res_feats_0", "high_res_feats_1", "point_coords", "point_labels", "mask_input",
            "has_mask_input"], ["masks", "iou_predictions"],
           {k: {0: "L"} for k in ["image_embed", "high_res_feats_0", "high_res_feats_1", "mask_input",
                                  "has_mask_input", "masks", "iou_predictions"]}
           | {"point_coords": {0: "L", 1: "n"}, "point_labels": {0: "L", 1: "n"}})
    return folder
