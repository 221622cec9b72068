"""Export the bundled segmenter to ONNX with SAM v1's encoder/decoder tensor contract, so the
one ``Sam1Onnx`` adapter runs it exactly like a user's SAM or MobileSAM export; and import such an
export back into torch (``import_onnx``), to fine-tune it."""

from __future__ import annotations

import warnings
from pathlib import Path

import onnx
import torch
from onnx import numpy_helper
from torch import nn

from annotator.segment.modeling.postprocess import mask_postprocessing
from annotator.segment.modeling.segmenter import Architecture, PromptableSegmenter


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
                          dynamic_axes={"image_embeddings": {2: "grid_h", 3: "grid_w"},
                                        "point_coords": {1: "num_points"}, "point_labels": {1: "num_points"},
                                        "mask_input": {2: "mask_h", 3: "mask_w"}, "masks": {2: "height", 3: "width"},
                                        "low_res_masks": {2: "mask_h", 3: "mask_w"}},
                          opset_version=17, dynamo=False)
    return enc, dec


def import_onnx(folder: Path, arch: Architecture = Architecture()) -> PromptableSegmenter:
    """The model ``export`` wrote to ``folder`` (built with ``arch``), back in torch, in eval mode — to fine-tune a
    shipped model whose training checkpoint is not kept. The exporter folds every BatchNorm into the convolution
    before it; each convolution gets its folded weights and bias, and its BatchNorm becomes the identity (zero
    mean, unit variance, unit scale, zero shift), so in eval mode the model computes what the graphs compute.
    Convolutions are found by the module path the exporter writes into their node names (from the model, or
    in the encoder's graph from the image encoder)."""
    model = PromptableSegmenter(arch).eval()
    modules = dict(model.named_modules())
    batch_norm_after = {id(a): b for m in model.modules() if isinstance(m, nn.Sequential)
                        for a, b in zip(m, list(m)[1:]) if isinstance(a, nn.Conv2d) and isinstance(b, nn.BatchNorm2d)}
    parameters = dict(model.named_parameters())
    with torch.no_grad():
        for graph_file in ("encoder.onnx", "decoder.onnx"):
            graph = onnx.load(str(folder / graph_file)).graph
            weights = {i.name: torch.from_numpy(numpy_helper.to_array(i).copy()) for i in graph.initializer}
            for node in graph.node:
                if node.op_type == "Conv":
                    path = _module_path(node.name)  # the encoder's nodes are named from the image encoder (the
                    conv = modules[path if path in modules else f"image_encoder.{path}"]  # contract calls features)
                    conv.weight.copy_(weights[node.input[1]])
                    bias = weights[node.input[2]] if len(node.input) > 2 else torch.zeros(conv.out_channels)
                    bn = batch_norm_after.get(id(conv))
                    if bn is None:
                        conv.bias.copy_(bias)
                    else:
                        bn.weight.fill_(1.0)
                        bn.bias.copy_(bias)
                        bn.running_mean.zero_()
                        bn.running_var.fill_(1.0 - bn.eps)
                elif node.op_type == "Gemm":  # a Linear: its parameters keep their names ("model." + path)
                    for name in node.input[1:]:
                        parameters[name.removeprefix("model.")].copy_(weights[name])
    return model


def _module_path(node_name: str) -> str:
    """'/mask_decoder/context/context.0/body/body.0/body.0.0/Conv' → 'mask_decoder.context.0.body.0.0'."""
    parts: list[str] = []
    for scope in node_name.strip("/").split("/")[:-1]:
        if parts and scope.startswith(parts[-1] + "."):
            parts[-1] = scope
        else:
            parts.append(scope)
    return ".".join(parts)
