"""Promptable segmenters run by onnxruntime, behind one small interface.

Two adapters cover the formats users bring (see ``../shared/notes/onnx_segmenters.md``):

* ``Sam1Onnx``: the official segment-anything decoder export (SAM v1, MobileSAM, and the bundled
  model) with a SAM-style encoder (padded 1024² input, or samexporter's ``--use-preprocess``).
* ``Sam2Onnx``: SAM2 / SAM2.1 image mode as exported by samexporter (encoder + decoder).

``load_segmenter`` picks the adapter from the graphs' tensor names and rejects graphs whose
tensors are missing or wrong with a message listing what was expected and what was found.
"""

from __future__ import annotations

import json
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from annotator.errors import InputError
from annotator.segment.transforms import ResizeLongestSide, Stretch
from annotator.threads import default_workers

BUNDLED_DIR = Path(__file__).parent / "bundled"
LOW_RES = 256
EMBED_STRIDE = 16  # encoder pixels per embedding cell (SAM v1: 1024 / 64)
# A decoder that takes any embedding size (the bundled one: convolutional) decodes a box prompt on the box and this
# many cells (256 encoder px) around it: its receptive field is ~15 cells, so within the box the mask is the whole
# grid's — on 71 held-out objects (seeds 0-2, masks cut to the box as the predictor does) mask IoU 1.000 with the
# whole grid's, lowest 1.000 (8 cells: 0.996, lowest 0.95). Only the predicted IoU moves, by 0.010 on average (its
# pooling sees the window, as in training on 384-px crops). `annotate eval segmenter`: box IoU 0.961 (default,
# seeds 0-5), 0.913 (hard), real ObChange masks 0.901 (lowest 0.783), each as on the whole grid. A typical object's
# window is a third of the grid (1421 of 4096 cells). `annotate bench pair --proposals`: 8 cells gave 146.0 s against
# 151.1 s, but moved masks enough to flip an object at the found-bar (test seed 0 recall 0.930 -> 0.896).
BOX_WINDOW_MARGIN = 16
OUTSIDE_WINDOW_LOGIT = -32.0  # the low-res logits beyond the decoded window: background


@dataclass
class Prompt:
    """One prompt in original image pixels (x, y): clicks, a box, a previous low-res mask."""

    points: np.ndarray | None = None  # (N, 2)
    labels: np.ndarray | None = None  # (N,) 1 positive, 0 negative
    box: np.ndarray | None = None  # (4,) x0, y0, x1, y1
    mask_input: np.ndarray | None = None  # (256, 256) logits, e.g. a previous Prediction.low_res[k]

    @classmethod
    def of(cls, box=None, points=(), labels=()) -> "Prompt":
        """A prompt from plain coordinates: a box (x0, y0, x1, y1) or None, clicks ((x, y), ...) with their labels."""
        return cls(np.array(points, np.float32).reshape(-1, 2) if points else None,
                   np.array(labels, np.float32) if points else None,
                   None if box is None else np.array(box, np.float32))

    def sam_points(self) -> tuple[np.ndarray, np.ndarray]:
        """Points and labels as SAM encodes them: clicks, then the box as labels 2 and 3."""
        pts = np.zeros((0, 2), np.float32) if self.points is None else np.asarray(self.points,
                                                                                  np.float32).reshape(-1, 2)
        lab = np.zeros(0, np.float32) if self.labels is None else np.asarray(self.labels, np.float32).reshape(-1)
        if len(pts) != len(lab):
            raise ValueError(f"{len(pts)} points but {len(lab)} labels")
        if self.box is not None:
            b = np.asarray(self.box, np.float32).reshape(2, 2)
            pts = np.concatenate([pts, b])
            lab = np.concatenate([lab, [2.0, 3.0]]).astype(np.float32)
        if len(pts) == 0 and self.mask_input is None:
            raise ValueError("a prompt needs points, a box or a mask")
        return pts, lab


@dataclass
class Prediction:
    masks: np.ndarray  # (K, H, W) bool, at the image's size
    scores: np.ndarray  # (K,) predicted IoU
    low_res: np.ndarray  # (K, 256, 256) logits, to feed back as Prompt.mask_input

    @property
    def best(self) -> int:
        return int(np.argmax(self.scores))


@dataclass
class Embedding:
    """An image's cached encoder output."""

    tensors: dict[str, np.ndarray]
    original_size: tuple[int, int]  # (H, W)
    extra: dict = field(default_factory=dict)


def session(path: Path, graph: bytes | None = None, threads: int | None = None, varying_shapes: bool = False):
    """A CPU session of ``path`` (or of ``graph``, a model made from it) with ``threads`` intra-op threads;
    by default OMP_NUM_THREADS where set (e.g. by Ray for a task), like torch, else all cores. With
    ``varying_shapes`` (inputs whose sizes change from call to call) no memory plan is kept: one made for a
    size is redone for the next (VSCDNet's heads: a 32-keyframe pair 2.3 -> 2.05 s, 1.0 -> 0.85 GB)."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = default_workers() if threads is None else threads
    # Idle threads sleep instead of spinning: the encoder's and the decoder's pools (and OpenCV's) take turns on
    # the same cores, and spinning pools starve each other (measured: embedding 72 -> 31 ms, decoding 65 -> 27 ms
    # per call when the two sessions alternate on 2 cores, as propagation does).
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    options.enable_mem_pattern = not varying_shapes
    try:
        return ort.InferenceSession(graph if graph is not None else str(path), options,
                                    providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own exception types for a bad file
        raise InputError(f"{path}: not a loadable ONNX model ({str(e).splitlines()[0][:200]})") from None


def _low_res_decoder(path: Path, full):
    """The SAM v1 decoder cut to what it computes before upsampling (predicted IoU and low-res logits).
    The export also upsamples all four masks to 1024² and to the image size inside the graph — half the
    decoder's time (onnxruntime runs every node, wanted or not); the adapter upsamples only what it returns.
    Where a graph cannot be cut, the whole one is used."""
    import onnx
    import onnx.utils

    inputs = sorted(SAM1_DECODER_INPUTS - {"orig_im_size"})
    try:
        cut = onnx.utils.Extractor(onnx.load(str(path))).extract_model(inputs, ["iou_predictions", "low_res_masks"])
    except Exception:  # onnx raises many types for graphs it cannot walk; the full graph still works
        return full, False
    if {i.name for i in cut.graph.input} != set(inputs):
        return full, False
    return session(path, cut.SerializeToString()), True


def _signature(sess) -> tuple[dict[str, tuple], dict[str, tuple]]:
    ins = {i.name: (i.type, tuple(i.shape)) for i in sess.get_inputs()}
    outs = {o.name: (o.type, tuple(o.shape)) for o in sess.get_outputs()}
    return ins, outs


class OnnxSegmenter(ABC):
    """Set an image once (``embed``), then decode many prompts against its embedding.

    ``clicks_single_mask``: answer a prompt of clicks alone with the single-mask output rather than
    the best of the three multimask outputs by predicted IoU. False for SAM's exports (SAM's advice
    for an ambiguous click); True for models made by ``annotate train segmenter``, whose training puts
    the whole loss on the single-mask output for every prompt: on held-out generated frames one
    click then scores 0.864 against 0.843 (validation seeds: 0.818 against 0.802)."""

    name: str
    clicks_single_mask: bool = False

    @abstractmethod
    def embed(self, image: np.ndarray) -> Embedding:
        """RGB uint8 (H, W, 3) → the cached embedding."""

    @abstractmethod
    def decode(self, embedding: Embedding, prompts: list[Prompt], multimask: bool) -> list[Prediction]:
        """One Prediction per prompt (K = 3 with ``multimask``, else 1)."""


SAM1_DECODER_INPUTS = {"image_embeddings", "point_coords", "point_labels", "mask_input", "has_mask_input",
                       "orig_im_size"}
SAM1_DECODER_OUTPUTS = {"masks", "iou_predictions", "low_res_masks"}
SAM2_DECODER_INPUTS = {"image_embed", "high_res_feats_0", "high_res_feats_1", "point_coords", "point_labels",
                       "mask_input", "has_mask_input"}
SAM2_DECODER_OUTPUTS = {"masks", "iou_predictions"}
SAM2_ENCODER_OUTPUTS = {"high_res_feats_0", "high_res_feats_1", "image_embed"}


class Sam1Onnx(OnnxSegmenter):
    name = "sam1"

    def __init__(self, encoder_path: Path, encoder, decoder, decoder_path: Path):
        self.encoder = encoder
        self.decoder, self.cut = _low_res_decoder(decoder_path, decoder)
        self.transform = ResizeLongestSide(1024)
        ins, outs = _signature(encoder)
        if "image_embeddings" not in outs:
            raise InputError(f"{encoder_path}: a SAM v1 encoder must output 'image_embeddings' [1,256,64,64]; "
                             f"found outputs {sorted(outs)}")
        if len(ins) != 1:
            raise InputError(f"{encoder_path}: a SAM v1 encoder takes one image input; found {sorted(ins)}")
        (self.encoder_input, (dtype, shape)), = ins.items()
        if dtype != "tensor(float)" or len(shape) not in (3, 4):
            raise InputError(f"{encoder_path}: encoder input '{self.encoder_input}' must be float32 [1,3,1024,1024] "
                             f"or [H,W,3] (--use-preprocess); found {dtype} {list(shape)}")
        self.preprocess_in_graph = len(shape) == 3
        _check_shape(encoder_path, f"encoder input '{self.encoder_input}'", shape,
                     (None, None, 3) if self.preprocess_in_graph else (1, 3, 1024, 1024))
        dec_ins, _ = _signature(decoder)
        self.channels = dec_ins["image_embeddings"][1][1]  # what the decoder reads (an int, or a free dimension)
        _check_shape(encoder_path, "encoder output 'image_embeddings'", outs["image_embeddings"][1],
                     (1, self.channels if isinstance(self.channels, int) else None, 64, 64))
        # A decoder that takes any embedding size (the bundled one, convolutional) runs on the window around a box;
        # SAM's own decoders fix the 64² grid.
        self.box_windows = not any(isinstance(d, int) for name in ("image_embeddings", "mask_input")
                                   for d in dec_ins[name][1][2:])

    def embed(self, image):
        h, w = image.shape[:2]
        apply = self.transform.apply_image_unpadded if self.preprocess_in_graph else self.transform.apply_image
        x = apply(image)
        (emb,) = self.encoder.run(["image_embeddings"], {self.encoder_input: x})
        if emb.ndim != 4 or (isinstance(self.channels, int) and emb.shape[1] != self.channels):
            raise InputError(f"the segmenter's encoder gave image_embeddings {list(emb.shape)}; its decoder reads "
                             f"[1,{self.channels},64,64]: pass an encoder and decoder exported together")
        return Embedding({"image_embeddings": emb.astype(np.float32)}, (h, w))

    def _window(self, box: np.ndarray | None, grid: tuple[int, int]) -> tuple[int, int, int, int]:
        """The embedding cells (row0, row1, col0, col1) the decoder runs on: a box prompt's box (encoder pixels)
        and ``BOX_WINDOW_MARGIN`` cells around it where the decoder takes windows, else the whole grid."""
        if box is None or not self.box_windows:
            return 0, grid[0], 0, grid[1]
        (x0, y0), (x1, y1) = box
        m = BOX_WINDOW_MARGIN
        return (max(0, int(y0 // EMBED_STRIDE) - m), min(grid[0], int(-(-y1 // EMBED_STRIDE)) + m),
                max(0, int(x0 // EMBED_STRIDE) - m), min(grid[1], int(-(-x1 // EMBED_STRIDE)) + m))

    def decode(self, embedding, prompts, multimask):
        out = []
        emb = embedding.tensors["image_embeddings"]
        fine = LOW_RES // (self.transform.target // EMBED_STRIDE)  # low-res cells per embedding cell (4)
        for p in prompts:
            pts, lab = p.sam_points()
            if p.box is None:  # no box: SAM expects one padding point
                pts = np.concatenate([pts, np.zeros((1, 2), np.float32)])
                lab = np.concatenate([lab, [-1.0]]).astype(np.float32)
            coords = self.transform.apply_coords(pts, embedding.original_size)
            r0, r1, c0, c1 = self._window(None if p.box is None else coords[-2:], emb.shape[2:])
            coords = coords - np.array([c0, r0], np.float32) * EMBED_STRIDE  # in the window
            has_mask = p.mask_input is not None
            mask_input = (np.asarray(p.mask_input, np.float32).reshape(1, 1, LOW_RES, LOW_RES) if has_mask
                          else np.zeros((1, 1, LOW_RES, LOW_RES), np.float32))
            window = np.s_[fine * r0:fine * r1, fine * c0:fine * c1]
            feeds = {
                "image_embeddings": np.ascontiguousarray(emb[:, :, r0:r1, c0:c1]),
                "point_coords": coords[None].astype(np.float32),
                "point_labels": lab[None].astype(np.float32),
                "mask_input": np.ascontiguousarray(mask_input[(..., *window)]),
                "has_mask_input": np.array([1.0 if has_mask else 0.0], np.float32),
            }
            if not self.cut:
                feeds["orig_im_size"] = np.array(embedding.original_size, np.float32)
            iou, low = self.decoder.run(["iou_predictions", "low_res_masks"], feeds)
            sel = slice(1, 4) if (multimask and low.shape[1] == 4) else slice(0, 1)
            logits = np.full((low[0, sel].shape[0], LOW_RES, LOW_RES), OUTSIDE_WINDOW_LOGIT, np.float32)
            logits[(..., *window)] = low[0, sel]
            masks = self.transform.postprocess_masks(logits, embedding.original_size) > 0
            out.append(Prediction(masks, iou[0, sel].astype(np.float32), logits))
        return out


class Sam2Onnx(OnnxSegmenter):
    name = "sam2"

    def __init__(self, encoder_path: Path, encoder, decoder):
        self.encoder, self.decoder = encoder, decoder
        self.transform = Stretch(1024)
        ins, outs = _signature(encoder)
        if "image" not in ins or not SAM2_ENCODER_OUTPUTS <= set(outs):
            raise InputError(f"{encoder_path}: a SAM2 encoder takes 'image' [1,3,1024,1024] and outputs "
                             f"{sorted(SAM2_ENCODER_OUTPUTS)}; found inputs {sorted(ins)}, outputs {sorted(outs)}")
        _check_shape(encoder_path, "encoder input 'image'", ins["image"][1], (1, 3, 1024, 1024))

    def embed(self, image):
        h, w = image.shape[:2]
        names = sorted(SAM2_ENCODER_OUTPUTS)
        arrays = self.encoder.run(names, {"image": self.transform.apply_image(image)})
        return Embedding(dict(zip(names, arrays)), (h, w))

    def decode(self, embedding, prompts, multimask):
        encoded = [p.sam_points() for p in prompts]
        n = max(1, max(len(pts) for pts, _ in encoded))
        L = len(prompts)
        coords = np.zeros((L, n, 2), np.float32)
        labels = np.full((L, n), -1.0, np.float32)  # padding points, ignored by the graph
        mask_input = np.zeros((L, 1, LOW_RES, LOW_RES), np.float32)
        has_mask = np.zeros(L, np.float32)
        for i, ((pts, lab), p) in enumerate(zip(encoded, prompts)):
            coords[i, :len(pts)] = self.transform.apply_coords(pts, embedding.original_size)
            labels[i, :len(lab)] = lab
            if p.mask_input is not None:
                mask_input[i, 0] = p.mask_input
                has_mask[i] = 1.0
        feeds = {"point_coords": coords, "point_labels": labels, "mask_input": mask_input, "has_mask_input": has_mask,
                 **{k: np.repeat(v, L, 0) for k, v in embedding.tensors.items()}}
        low, iou = self.decoder.run(["masks", "iou_predictions"], feeds)
        out = []
        for i in range(L):
            sel = np.arange(low.shape[1]) if multimask else np.array([int(np.argmax(iou[i]))])
            lr = low[i, sel].astype(np.float32)
            masks = self.transform.postprocess_masks(lr, embedding.original_size) > 0
            out.append(Prediction(masks, iou[i, sel].astype(np.float32), lr))
        return out


def _model_files(path: Path) -> tuple[Path, Path]:
    """(encoder, decoder) from a folder holding both, or from either file of a named pair."""
    if path.is_dir():
        onnx = sorted(path.glob("*.onnx"))
        enc = [p for p in onnx if "encoder" in p.name]
        dec = [p for p in onnx if "decoder" in p.name]
        if len(enc) != 1 or len(dec) != 1:
            raise InputError(f"{path}: expected one *encoder*.onnx and one *decoder*.onnx; found "
                             f"{[p.name for p in onnx] or 'no .onnx files'}")
        return enc[0], dec[0]
    if not path.is_file():
        raise InputError(f"{path}: no such model file or folder")
    for a, b in (("encoder", "decoder"), ("decoder", "encoder")):
        if a in path.name:
            other = path.with_name(path.name.replace(a, b))
            if not other.is_file():
                raise InputError(f"{path}: its {b} {other.name} is missing; put both graphs in one folder")
            return (path, other) if a == "encoder" else (other, path)
    raise InputError(f"{path}: cannot tell encoder from decoder; name the files *encoder*.onnx and *decoder*.onnx")


def load_segmenter(model: str | Path = "bundled") -> OnnxSegmenter:
    """Open an encoder/decoder pair; ``"bundled"`` is the model shipped with the package."""
    path = BUNDLED_DIR if str(model) == "bundled" else Path(model)
    enc_path, dec_path = _model_files(path)
    encoder, decoder = session(enc_path), session(dec_path)
    ins, outs = _signature(decoder)
    found = f"found inputs {sorted(ins)}, outputs {sorted(outs)}"
    if SAM1_DECODER_INPUTS <= set(ins) and SAM1_DECODER_OUTPUTS <= set(outs):
        _check_dtypes(dec_path, ins, SAM1_DECODER_INPUTS)
        segmenter = Sam1Onnx(enc_path, encoder, decoder, dec_path)
        segmenter.clicks_single_mask = _trained_here(enc_path.parent)
        return segmenter
    if SAM2_DECODER_INPUTS <= set(ins) and SAM2_DECODER_OUTPUTS <= set(outs):
        _check_dtypes(dec_path, ins, SAM2_DECODER_INPUTS)
        return Sam2Onnx(enc_path, encoder, decoder)
    raise InputError(
        f"{dec_path}: not a SAM-family decoder. Expected SAM v1 inputs {sorted(SAM1_DECODER_INPUTS)} and outputs "
        f"{sorted(SAM1_DECODER_OUTPUTS)}, or SAM2 inputs {sorted(SAM2_DECODER_INPUTS)} and outputs "
        f"{sorted(SAM2_DECODER_OUTPUTS)}; {found}")


def _trained_here(folder: Path) -> bool:
    """Whether ``folder`` holds a model made by ``annotate train segmenter`` (its model.json says so)."""
    try:
        card = json.loads((folder / "model.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(card, dict) and "train_seeds" in card and "best_val_iou_mask0" in card


def _check_shape(path: Path, what: str, shape: tuple, expected: tuple) -> None:
    """A graph's declared shape against the one this adapter feeds or reads (None, or a free dimension in the
    graph: any size): a wrong export is refused when loaded, not by onnxruntime in the middle of a run."""
    ok = len(shape) == len(expected) and all(e is None or not isinstance(d, int) or d == e
                                             for d, e in zip(shape, expected))
    if not ok:
        want = ",".join("N" if e is None else str(e) for e in expected)
        raise InputError(f"{path}: {what} has shape {list(shape)}, expected [{want}]; export the model for this "
                         "input (README: 'Segmenter')")


def _check_dtypes(path: Path, ins: dict, names: set[str]) -> None:
    wrong = {n: ins[n][0] for n in names if ins[n][0] != "tensor(float)"}
    if wrong:
        raise InputError(f"{path}: decoder inputs must be float32; found {wrong}")
