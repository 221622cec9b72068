"""VSCDNet's convolution stacks run by onnxruntime, for float32 inference on CPUs.

The change head, the decoder and the matching projection are exported from the loaded weights, in
memory, when a float32 ``VSCDPredictor`` is made (about 0.5 s): no second copy of the weights to keep in
step with ``weights.pt``. Why: onnxruntime fuses each convolution with its ReLU and runs them in its blocked
layout; on a 2-core CPU the decoder runs 1.5x and the change head 1.3x faster than torch's channels-last
float32 (a whole 32-keyframe prediction about 1.1x: the rest is the encoder, the prior flows and the warps),
logits within 2e-5 of torch's; the sessions' memory arenas add about 0.13 GB. The correspondence, fusion
and warps (grid sampling, index sums) stay in torch; under bfloat16 autocast the torch modules run
(``VSCDPredictor``)."""

from __future__ import annotations

import copy
import io
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from annotator.segment.onnx_models import session
from vscd_model.modeling.vscdnet import VSCDNet


class OnnxModule(nn.Module):
    """A module of float32 tensors in, one tensor out, run by an onnxruntime session of its export; every
    dimension of the example inputs but the channels is free."""

    def __init__(self, module: nn.Module, example: tuple[torch.Tensor, ...], threads: int, name: str):
        super().__init__()
        self.names = [f"input_{i}" for i in range(len(example))]
        free = {n: {0: "batch", 2: "height", 3: "width"} for n in self.names}
        graph = io.BytesIO()
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
            torch.onnx.export(copy.deepcopy(module).float().eval().to(memory_format=torch.contiguous_format),
                              example, graph, input_names=self.names, output_names=["output"],
                              dynamic_axes={**free, "output": {0: "batch", 2: "height", 3: "width"}},
                              opset_version=17, dynamo=False)
        self.session = session(Path(f"<VSCDNet {name}>"), graph=graph.getvalue(), threads=threads,
                               varying_shapes=True)  # the candidates per chunk vary

    def forward(self, *tensors: torch.Tensor) -> torch.Tensor:
        feeds = {n: np.ascontiguousarray(t.detach().float().numpy()) for n, t in zip(self.names, tensors)}
        (out,) = self.session.run(None, feeds)
        return torch.from_numpy(out)


def onnx_heads(model: VSCDNet, threads: int) -> VSCDNet:
    """A copy of ``model`` (sharing its other modules) whose change head, decoder and matching projection
    run in onnxruntime with ``threads`` intra-op threads."""
    dim, grid = model.encoder.embed_dim, model.encoder.input_size // model.encoder.stride
    tokens = torch.zeros(2, dim, grid, grid)
    guide = torch.zeros(2, model.decoder.guide_channels, model.encoder.input_size, model.encoder.input_size)
    fast = copy.copy(model)
    fast._modules = dict(model._modules)  # the copy's own module table: the model keeps its torch modules
    fast.change_head = OnnxModule(model.change_head, (tokens, tokens), threads, "change head")
    fast.decoder = OnnxModule(model.decoder, (torch.zeros(2, model.conf.change_channels, grid, grid), guide),
                              threads, "decoder")
    if model.match_proj is not None:
        fast.match_proj = OnnxModule(model.match_proj, (tokens,), threads, "matching projection")
    return fast.eval()
