"""Export the bundled segmenter to ONNX with SAM v1's encoder/decoder tensor contract, so the
one ``Sam1Onnx`` adapter runs it exactly like a user's SAM or MobileSAM export."""

from __future__ import annotations

import warnings
from pathlib import Path

import torch
from torch import nn

from annotator.segment.modeling.postprocess import mask_postprocessing
from annotator.segment.modeling.segmenter import PromptableSegmenter


SEMANTIC_OUTPUT = "semantic_tokens"  # the encoder's named second output


class SamEncoderContract(nn.Module):
    def __init__(self, model: PromptableSegmenter):
        super().__init__()
        self.model = model

    def forward(self, images):  # [1,3,1024,1024] normalised → image_embeddings [1,256,64,64]
        semantic, detail = self.model.image_encoder.features(images)
        # also by name: the stride-16 context channels, VSCDNet's frozen backbone (SAM adapters ignore it)
        return torch.cat([semantic, detail], 1), semantic


class SamDecoderContract(nn.Module):
    def __init__(self, model: PromptableSegmenter):
        super().__init__()
        self.model = model

    def forward(self, image_embeddings, point_coords, point_labels, mask_input, has_mask_input, orig_im_size):
        low, iou = self.model.decode(image_embeddings, point_coords, point_labels, mask_input, has_mask_input)
        return mask_postprocessing(low, orig_im_size), iou, low


def export(model: PromptableSegmenter, out_dir: Path) -> tuple[Path, Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    model = model.eval()  # the contracts are exported in eval mode too, so export leaves the model in it
    enc, dec = out_dir / "encoder.onnx", out_dir / "decoder.onnx"
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        torch.onnx.export(SamEncoderContract(model).eval(), (torch.zeros(1, 3, 1024, 1024),), str(enc),
                          input_names=["images"], output_names=["image_embeddings", SEMANTIC_OUTPUT], opset_version=17,
                          dynamo=False)
        args = (torch.zeros(1, 256, 64, 64), torch.tensor([[[500.0, 400.0], [0.0, 0.0]]]), torch.tensor([[1.0, -1.0]]),
                torch.zeros(1, 1, 256, 256), torch.zeros(1), torch.tensor([480.0, 640.0]))
        torch.onnx.export(SamDecoderContract(model).eval(), args, str(dec),
                          input_names=["image_embeddings", "point_coords", "point_labels", "mask_input",
                                       "has_mask_input", "orig_im_size"],
                          output_names=["masks", "iou_predictions", "low_res_masks"],
                          dynamic_axes={"point_coords": {1: "num_points"}, "point_labels": {1: "num_points"},
                                        "masks": {2: "height", 3: "width"}},
                          opset_version=17, dynamo=False)
    return enc, dec
