"""The bundled frame encoder: the project's own promptable segmenter's image encoder, frozen.

This mirrors the paper (a frozen SAM-ViT; here the SAM-contract CNN the project trains on its own
generated frames, ``annotate train segmenter``). Its stride-16 semantic branch is cut out of the
segmenter's ONNX encoder with resizable input (``make_resizable``, done once by training and
shipped in the model folder) and run at ``scale`` × the model's input size, so the tokens sit at
stride 16 / scale of the model's input (8 for scale 2). In float32 onnxruntime runs it; under
bfloat16 autocast (``VSCDPredictor`` on CPUs with bfloat16 hardware) the same graph runs as torch
convolutions, channels-last (``ConvGraph``), with the 2× upsampling folded into its first
convolution (``fold_upsampling``): 3× faster than onnxruntime's float32."""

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


class ConvGraph(nn.Module):
    """An ONNX graph made only of 2-D Conv, Relu, Add and Identity nodes (the cut encoder is one) as
    torch modules, so that it can run in bfloat16 on oneDNN. (The onnx2torch package would do this, but it
    requires torchvision, whose wheels pull a CUDA build of torch.) Refuses any other graph."""

    OPS = {"Conv", "Relu", "Add", "Identity"}

    def __init__(self, model):
        super().__init__()
        from onnx import numpy_helper

        graph = model.graph
        other = sorted({n.op_type for n in graph.node} - self.OPS)
        if other or len(graph.input) != 1 or len(graph.output) != 1:
            raise ValueError(f"not a Conv/Relu/Add graph with one input and output (has {other or 'several inputs'})")
        weights = {t.name: torch.from_numpy(numpy_helper.to_array(t).copy()) for t in graph.initializer}
        source = {name: name for name in weights}  # a weight's name -> the initializer holding it
        self.input, self.output, self.steps, convs = graph.input[0].name, graph.output[0].name, [], []
        self.initializers: list[tuple[str, str | None]] = []  # per convolution: its weight's and bias's initializers
        for node in graph.node:
            if node.op_type == "Identity" and node.input[0] in weights:  # an alias of a weight
                weights[node.output[0]] = weights[node.input[0]]
                source[node.output[0]] = source[node.input[0]]
            elif node.op_type == "Conv":
                a = {x.name: list(x.ints) if x.ints else x.s.decode() if x.s else x.i for x in node.attribute}
                pads = a.get("pads", [0, 0, 0, 0])
                if pads[:2] != pads[2:] or a.get("auto_pad", "NOTSET") != "NOTSET":
                    raise ValueError(f"Conv {node.name}: asymmetric or automatic padding")
                w = weights[node.input[1]]
                conv = nn.Conv2d(w.shape[1] * a.get("group", 1), w.shape[0], tuple(w.shape[2:]),
                                 tuple(a.get("strides", [1, 1])), tuple(pads[:2]), tuple(a.get("dilations", [1, 1])),
                                 a.get("group", 1), bias=len(node.input) > 2)
                conv.weight.data.copy_(w)
                if conv.bias is not None:
                    conv.bias.data.copy_(weights[node.input[2]])
                self.steps.append((len(convs), [node.input[0]], node.output[0]))
                self.initializers.append((source[node.input[1]], source[node.input[2]] if conv.bias is not None
                                          else None))
                convs.append(conv)
            else:
                self.steps.append((node.op_type, list(node.input), node.output[0]))
        self.convs = nn.ModuleList(convs).requires_grad_(False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        values = {self.input: x}
        for op, inputs, output in self.steps:
            args = [values[i] for i in inputs]
            values[output] = (self.convs[op](args[0]) if isinstance(op, int) else torch.relu(args[0]) if op == "Relu"
                              else args[0] + args[1] if op == "Add" else args[0])
        return values[self.output]


class TunedSegmenterEncoder(nn.Module):
    """A :class:`SegmenterEncoder` trained with the heads (``annotate train model`` with a conf's
    ``train_encoder``): its graph as torch convolutions that learn, the frames upsampled as the ONNX encoder
    upsamples them; ``save`` writes the learned weights back into the ONNX file, which is what a model folder
    ships and runs (the tuned encoder is then frozen again)."""

    frozen = False

    def __init__(self, encoder: SegmenterEncoder):
        super().__init__()
        import onnx

        self.onnx_path, self.input_size, self.scale = encoder.onnx_path, encoder.input_size, encoder.scale
        self.stride, self.embed_dim = encoder.stride, encoder.embed_dim
        self.graph = ConvGraph(onnx.load(str(encoder.onnx_path))).requires_grad_(True)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        size = self.input_size * self.scale
        return self.graph(F.interpolate(images.float(), size=(size, size), mode="bilinear", align_corners=False))

    def save(self, out: Path) -> None:
        """The ONNX encoder this was built from, with the learned weights in its initializers, written to ``out``."""
        import onnx
        from onnx import numpy_helper

        model = onnx.load(str(self.onnx_path))
        learned = {}
        for conv, (weight, bias) in zip(self.graph.convs, self.graph.initializers):
            learned[weight] = conv.weight
            if bias is not None:
                learned[bias] = conv.bias
        for tensor in model.graph.initializer:
            if tensor.name in learned:
                value = learned[tensor.name].detach().numpy().astype(numpy_helper.to_array(tensor).dtype)
                tensor.CopyFrom(numpy_helper.from_array(value, tensor.name))
        with atomic_file(out) as tmp:
            onnx.save(model, str(tmp))


# bilinear ×2 upsampling (align_corners=False, edges clamped) in 1-D: the 4 upsampled pixels under a
# stride-4 window are these mixes of the 4 edge-padded input pixels under a stride-2 window
_UPSAMPLE_2X = torch.tensor([[0.25, 0.75, 0, 0], [0, 0.75, 0.25, 0], [0, 0.25, 0.75, 0], [0, 0, 0.75, 0.25]])


def fold_upsampling(conv: nn.Conv2d) -> nn.Conv2d | None:
    """A 4×4 stride-4 patchifying convolution of a bilinearly 2×-upsampled image, as one 4×4 stride-2
    convolution of the image padded by one edge pixel (the same values up to rounding, a quarter of the
    input); None for any other convolution."""
    if (conv.kernel_size, conv.stride, conv.padding, conv.dilation, conv.groups) != ((4, 4), (4, 4), (0, 0), (1, 1), 1):
        return None
    folded = nn.Conv2d(conv.in_channels, conv.out_channels, 4, 2, bias=conv.bias is not None)
    folded.weight.data.copy_(torch.einsum("ocyx,yY,xX->ocYX", conv.weight.data.float(), _UPSAMPLE_2X, _UPSAMPLE_2X))
    if conv.bias is not None:
        folded.bias.data.copy_(conv.bias.data)
    return folded.requires_grad_(False)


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
        self.input_name, self.onnx_path, self._graph, self._folded = inputs[0].name, Path(onnx_path), None, False

    def _torch_graph(self) -> ConvGraph | None:
        """The graph as torch modules (built on first use, None where the graph has other operators). At
        scale 2, a first 4×4 stride-4 convolution is folded with the upsampling (``fold_upsampling``):
        the graph then takes the frames at their own size, edge-padded by one pixel (2× faster)."""
        if self._graph is None:
            import onnx

            try:
                graph = ConvGraph(onnx.load(str(self.onnx_path)))
            except ValueError:
                self._graph = False
                return None
            first = [step for step in graph.steps if graph.input in step[1]]
            folded = (fold_upsampling(graph.convs[0]) if self.scale == 2 and len(first) == 1 and first[0][0] == 0
                      else None)
            if folded is not None:
                graph.convs[0] = folded
            self._graph, self._folded = graph.eval().to(memory_format=torch.channels_last), folded is not None
        return self._graph or None

    def _upsampled(self, images: torch.Tensor) -> torch.Tensor:
        size = self.input_size * self.scale
        return F.interpolate(images.float(), size=(size, size), mode="bilinear", align_corners=False)

    def _graph_input(self, images: torch.Tensor) -> torch.Tensor:
        """What the torch graph takes: the edge-padded frames where the upsampling is folded in, else upsampled."""
        return F.pad(images.float(), (1, 1, 1, 1), mode="replicate") if self._folded else self._upsampled(images)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        bfloat16 = torch.is_autocast_enabled("cpu") and torch.get_autocast_dtype("cpu") == torch.bfloat16
        graph = self._torch_graph() if bfloat16 else None
        out = []
        with torch.no_grad():
            for i in range(0, len(images), self.batch):
                if graph is not None:
                    x = self._graph_input(images[i:i + self.batch]).contiguous(memory_format=torch.channels_last)
                    out.append(graph(x).float().contiguous())
                else:
                    x = self._upsampled(images[i:i + self.batch])
                    (tokens,) = self.session.run(None, {self.input_name: np.ascontiguousarray(x.numpy())})
                    out.append(torch.from_numpy(tokens))
        return torch.cat(out)
