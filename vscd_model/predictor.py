"""VSCDPredictor: frames in, change probabilities at the frames' size out.

Owns preprocessing (``transforms``) and keeps the last keyframe pass (reference tokens and
frames, their prepared prior flow, P_frame, candidate sets) so that other query frames can be
predicted from their nearest query keyframe's candidates without redoing stage 1. Stages 2-3
run in chunks of query frames to bound memory."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from vscd_model import transforms
from vscd_model.modeling.vscdnet import VSCDNet
from vscd_model.prior_flow import FlowPrior


@dataclass
class KeyframePrediction:
    probs: np.ndarray               # (T_q, H, W) float32 change probability per query keyframe
    matching: np.ndarray            # (T_q, T_r) P_frame
    candidates: list[list[int]]     # S_t as reference keyframe positions, anchor first


class VSCDPredictor:
    def __init__(self, model: VSCDNet, chunk: int = 8):
        self.model, self.chunk = model.eval(), chunk
        self.size = model.encoder.input_size
        self._ref_tokens = self._ref_images = self._prior = self._matching = self._candidates = None

    def _encode(self, frames: np.ndarray, progress=None) -> torch.Tensor:
        out = []
        for i in range(0, len(frames), self.chunk):
            out.append(self.model.encode(transforms.to_tensor(frames[i:i + self.chunk])))
            if progress is not None:
                progress.update(len(frames[i:i + self.chunk]))
        return torch.cat(out)

    def _decode(self, tokens_query, query, candidates, matching, frame_size, progress=None) -> np.ndarray:
        probs = []
        prior = self._prior.set_query(query) if self._prior is not None else None
        for i in range(0, len(query), self.chunk):
            sl = slice(i, i + self.chunk)
            chunk_prior = None if prior is None else (lambda q, r, i=i: prior(q + i, r))
            logits = self.model.change_logits(tokens_query[sl], self._ref_tokens, transforms.to_tensor(query[sl]),
                                              candidates[sl], matching[sl], self._ref_images, chunk_prior)
            for p in torch.sigmoid(logits[:, 0]).numpy():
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
        self._ref_tokens = self._encode(ref, progress)
        self._ref_images = transforms.to_tensor(ref)
        self._prior = FlowPrior(ref) if self.model.conf.prior_flow else None
        tokens_query = self._encode(query, progress)
        _, P, cands = self.model.match(tokens_query, self._ref_tokens)
        self._matching, self._candidates = P, cands
        probs = self._decode(tokens_query, query, cands, P, frame_size, progress)
        return KeyframePrediction(probs, P.numpy(), cands)

    @torch.inference_mode()
    def predict_from_keyframes(self, query_frames: list[np.ndarray], nearest: list[int]) -> np.ndarray:
        """Probabilities for other query frames, each with the candidates and C_f of its nearest
        query keyframe (position ``nearest[i]`` in the last ``predict`` call)."""
        if self._ref_tokens is None:
            raise RuntimeError("call predict() on the keyframes first")
        query = transforms.resize_frames(query_frames, self.size)
        tokens = self._encode(query)
        return self._decode(tokens, query, [self._candidates[k] for k in nearest], self._matching[nearest],
                            query_frames[0].shape[1::-1])
