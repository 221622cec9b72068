"""The bundled frame encoder: the project's own promptable segmenter's image encoder, frozen.

This mirrors the paper (a frozen SAM-ViT; here the SAM-contract CNN the project trains on its own
generated frames, ``annotate train segmenter``). Its stride-16 semantic branch is cut out of the
segmenter's ONNX encoder with resizable input (``make_resizable``, done once by training and
shipped in the model folder) and run by onnxruntime at ``scale`` × the model's input size, so the
tokens sit at stride 16 / scale of the model's input (8 for scale 2)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from annotator.errors import InputError
from annotator.io.atomic import atomic_file
from annotator.segment.export import SEMANTIC_OUTPUT  # the 128 stride-16 channels, exported by name
from annotator.segment.onnx_models import session



def make_resizable(segmenter_encoder: Path, out: Path) -> None:
    """Write the semantic branch of a bundled-segmenter ONNX encoder with dynamic batch and size."""
    import onnx
    from onnx.utils import Extractor

    model = onnx.shape_inference.infer_shapes(onnx.load(str(segmenter_encoder)))
    sub = Extractor(model).extract_model([model.graph.input[0].name], [SEMANTIC_OUTPUT])
    for tensor, names in ((sub.graph.input[0], ("batch", None, "height", "width")),
                          (sub.graph.output[0], ("batch", None, "tokens_h", "tokens_w"))):
        for dim, name in zip(tensor.type.tensor_type.shape.dim, names):
            if name:
                dim.dim_param = name
    del sub.graph.value_info[:]
    with atomic_file(out) as tmp:
        onnx.save(sub, str(tmp))


class SegmenterEncoder(nn.Module):
    """(B, 3, S, S) normalised images → (B, 128, S·scale/16, S·scale/16) frozen tokens."""

    frozen = True

    def __init__(self, onnx_path: Path, input_size: int = 256, scale: int = 2, threads: int = 2, batch: int = 8):
        super().__init__()
        if 16 % scale:
            raise ValueError(f"scale must divide 16, got {scale}")
        self.input_size, self.scale, self.batch = input_size, scale, batch
        self.stride, self.embed_dim = 16 // scale, 128
        self.session = session(Path(onnx_path), threads=threads)
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        fits = (len(inputs) == 1 and len(inputs[0].shape) == 4 and inputs[0].shape[1] == 3
                and len(outputs) == 1 and len(outputs[0].shape) == 4 and outputs[0].shape[1] == self.embed_dim)
        if not fits:
            got = ", ".join(f"{t.name} {t.shape}" for t in [*inputs, *outputs])
            raise InputError(f"{onnx_path}: not a VSCDNet frame encoder (expects one (B, 3, H, W) input and one "
                             f"(B, {self.embed_dim}, h, w) output; has {got}); pass the model folder "
                             "'annotate train model' wrote")
        self.input_name = inputs[0].name

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        size = self.input_size * self.scale
        out = []
        with torch.no_grad():
            for i in range(0, len(images), self.batch):
                x = F.interpolate(images[i:i + self.batch].float(), size=(size, size), mode="bilinear",
                                  align_corners=False)
                (tokens,) = self.session.run(None, {self.input_name: np.ascontiguousarray(x.numpy())})
                out.append(torch.from_numpy(tokens))
        return torch.cat(out)
