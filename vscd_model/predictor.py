"""VSCDPredictor: frames in, change probabilities at the frames' size out.

Owns preprocessing (``transforms``) and keeps the last keyframe pass (reference tokens and
frames, their prepared prior flow, P_frame, candidate sets) so that other query frames can be
predicted from their nearest query keyframe's candidates without redoing stage 1. Stages 2-3
run in chunks of query frames to bound memory. The convolutions run in the channels-last layout (oneDNN's
fast one on CPUs: in float32 a 32-keyframe pair 1.2× faster than in NCHW, probabilities within 1e-5 of
NCHW's). Where the CPU computes bfloat16 in hardware (AVX512-BF16 / AMX) the encoder and stages 2-3 run
under bfloat16 autocast (the decoder is 5× faster than in float32; masks differ from float32's on about
one pixel in 10⁴); the correlation, fusion weights and residual stay float32 either way. ``precision``
"float32" turns it off; in float32 the change head, decoder and matching projection run in onnxruntime
(``onnx_heads``: a 32-keyframe pair about 1.1x faster, probabilities within 2e-5 of torch's)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from vscd_model import transforms
from vscd_model.modeling.vscdnet import VSCDNet
from vscd_model.onnx_heads import onnx_heads
from vscd_model.prior_flow import FlowPrior


@dataclass
class KeyframePrediction:
    probs: np.ndarray               # (T_q, H, W) float32 change probability per query keyframe
    matching: np.ndarray            # (T_q, T_r) P_frame
    candidates: list[list[int]]     # S_t as reference keyframe positions, anchor first
    aligned: list[int] | None = None  # per query keyframe: its candidates the prior aligned by a homography


PRECISIONS = ("auto", "float32", "bfloat16")


def resolve_precision(precision: str) -> str:
    """"float32" or "bfloat16": "auto" is bfloat16 where this CPU has bfloat16 arithmetic in hardware
    (elsewhere oneDNN emulates it, slowly)."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision != "auto":
        return precision
    checks = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
    native = any(getattr(torch.cpu, name, lambda: False)() for name in checks)
    return "bfloat16" if native else "float32"


class VSCDPredictor:
    def __init__(self, model: VSCDNet, chunk: int = 4, precision: str = "auto"):
        self.chunk, self.precision = chunk, resolve_precision(precision)
        model.eval().to(memory_format=torch.channels_last)  # oneDNN's fast layout, float32 and bfloat16 alike
        self.model = model if self.bfloat16 else onnx_heads(model, torch.get_num_threads())
        self.size = model.encoder.input_size
        self._ref_tokens = self._ref_images = self._prior = self._matching = self._candidates = None

    @property
    def bfloat16(self) -> bool:
        return self.precision == "bfloat16"

    def _autocast(self):
        return torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bfloat16)

    def _encode(self, images: torch.Tensor, progress=None) -> torch.Tensor:
        out = []
        for i in range(0, len(images), self.chunk):
            with self._autocast():
                out.append(self.model.encode(images[i:i + self.chunk]).float())
            if progress is not None:
                progress.update(len(images[i:i + self.chunk]))
        return torch.cat(out)

    def _decode(self, tokens_query, query, query_images, candidates, matching, frame_size,
                progress=None) -> np.ndarray:
        probs = []
        prior = self._prior.set_query(query) if self._prior is not None else None
        for i in range(0, len(query), self.chunk):
            sl = slice(i, i + self.chunk)
            chunk_prior = None if prior is None else (lambda q, r, i=i: prior(q + i, r))
            with self._autocast():
                logits = self.model.change_logits(tokens_query[sl], self._ref_tokens, query_images[sl],
                                                  candidates[sl], matching[sl], self._ref_images, chunk_prior)
            for p in torch.sigmoid(logits[:, 0].float()).numpy():
                probs.append(transforms.to_frame_size(p, frame_size))
            if progress is not None:
                progress.update(len(query[sl]))
        return np.stack(probs)

    @torch.inference_mode()
    def predict(self, ref_frames: list[np.ndarray], query_frames: list[np.ndarray],
                progress=None) -> KeyframePrediction:
        """Change probabilities for every query keyframe against the reference keyframes."""
        frame_size = query_frames[0].shape[1::-1]
        ref = transforms.resize_frames(ref_frames, self.size)
        query = transforms.resize_frames(query_frames, self.size)
        self._ref_images, query_images = transforms.to_tensor(ref), transforms.to_tensor(query)
        self._ref_tokens = self._encode(self._ref_images, progress)
        self._prior = FlowPrior(ref, out_size=self.model.flow_size(self.size)) if self.model.conf.prior_flow else None
        tokens_query = self._encode(query_images, progress)
        _, P, cands = self.model.match(tokens_query, self._ref_tokens)
        self._matching, self._candidates = P, cands
        probs = self._decode(tokens_query, query, query_images, cands, P, frame_size, progress)
        aligned = (None if self._prior is None else
                   [sum(self._prior.reliable.get((q, r), False) for r in cand) for q, cand in enumerate(cands)])
        return KeyframePrediction(probs, P.numpy(), cands, aligned)

    @torch.inference_mode()
    def predict_from_keyframes(self, query_frames: list[np.ndarray], nearest: list[int]) -> np.ndarray:
        """Probabilities for other query frames, each with the candidates and C_f of its nearest
        query keyframe (position ``nearest[i]`` in the last ``predict`` call)."""
        if self._ref_tokens is None:
            raise RuntimeError("call predict() on the keyframes first")
        query = transforms.resize_frames(query_frames, self.size)
        images = transforms.to_tensor(query)
        return self._decode(self._encode(images), query, images, [self._candidates[k] for k in nearest],
                            self._matching[nearest], query_frames[0].shape[1::-1])
