"""VSCDNet: query-centric multi-reference change detection between two keyframe sequences.

Stage 1 matches query keyframes to reference keyframes (``FrameAlignment``) and builds each
query keyframe's candidate set S_t (``candidates``); stage 2 warps every candidate's patch tokens
onto the query by local soft-argmax correspondence and computes a change feature; stage 3 fuses
the candidates' features weighted by C_f · C_sp and decodes once per query keyframe with the
query RGB injected. Ablation switches live in ``Switches``; they change inference, not weights.
Extensions (``HeadConf``; off by default, so the defaults are the paper's model): coarse-to-fine
correspondence or a classical prior flow (``vscd_model.prior_flow``) for the window to search
around, a learned matching projection of the tokens, and the flow-warped reference pixels as a
second decoder guide.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch
from torch import nn

from vscd_model.modeling.candidates import CandidateConf, candidate_sets
from vscd_model.modeling.change_head import ChangeHead
from vscd_model.modeling.correspondence import (coarse_displacement, expected_displacement, fuse, local_correlation,
                                                patch_confidence, pixel_residual, to_pixels, to_tokens, warp)
from vscd_model.modeling.decoder import QueryGuidedDecoder
from vscd_model.modeling.frame_alignment import FrameAlignment


@dataclass(frozen=True)
class Switches:
    """The paper's module ablations."""

    alignment_token: bool = True
    frame_confidence: bool = True   # C_f in the fusion weights
    patch_confidence: bool = True   # C_sp in the fusion weights
    top1_only: bool = False         # S_t = {ŝ(t)}


@dataclass(frozen=True)
class HeadConf:
    heads: int = 8
    frame_temperature: float = 0.5
    window: int = 5
    patch_temperature: float = 1.0
    coarse_levels: int = 0          # 0: the paper's single k×k window; n: n coarser levels first
    prior_flow: bool = False        # an extension: search the window around a classical prior flow
    c_peak: float = 1.0
    c_entropy: float = 1.0
    fusion_eps: float = 1e-6
    change_reduced: int = 32
    change_channels: int = 64
    pixel_residual: bool = False    # an extension: the decoder also sees the flow-warped reference pixels
    residual_scale: int = 1         # the pixel flow and residual at 1/n of the input size (2: 4× less work)
    decoder_widths: tuple[int, ...] | None = None   # None: halve the channels at each ×2 step
    match_channels: int = 0         # 0: correlate the encoder's tokens (the paper); n: a learned n-d projection
    candidates: CandidateConf = field(default_factory=CandidateConf)

    @classmethod
    def from_dict(cls, d: dict) -> "HeadConf":
        d = dict(d)
        d["candidates"] = CandidateConf(**d.get("candidates", {}))
        if d.get("decoder_widths") is not None:
            d["decoder_widths"] = tuple(d["decoder_widths"])
        return cls(**d)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class VSCDOutput:
    logits: torch.Tensor           # (T_q, 1, S, S) change logits at the input resolution
    alignment: torch.Tensor        # A, (T_q, T_r)
    matching: torch.Tensor         # P_frame, (T_q, T_r)
    candidates: list[list[int]]    # S_t, anchor first
    displacement: torch.Tensor     # (Σ|S_t|, 2, h, w) patch flow per candidate (query-major order), token units
    prior: torch.Tensor | None = None  # the prior flow it refines, token units (with ``prior_flow``)


# (query positions, reference positions) → (N, 2, s, s) pixel flows on an s×s grid of the frames (in its pixels;
# the model's ``flow_size``, else resized), e.g. a ``prior_flow.FlowPrior``
PriorFn = Callable[[np.ndarray, np.ndarray], torch.Tensor]


class VSCDNet(nn.Module):
    def __init__(self, encoder: nn.Module, conf: HeadConf = HeadConf(), switches: Switches = Switches()):
        super().__init__()
        self.encoder, self.conf, self.switches = encoder, conf, switches
        if encoder.stride % conf.residual_scale:
            raise ValueError(f"residual_scale {conf.residual_scale} must divide the token stride {encoder.stride}")
        dim = encoder.embed_dim
        self.alignment = FrameAlignment(dim, conf.heads, conf.frame_temperature)
        self.change_head = ChangeHead(dim, conf.change_reduced, conf.change_channels)
        # the paper correlates SAM's tokens; a small frozen encoder's tokens need a learned projection to match well
        self.match_proj = (nn.Sequential(nn.Conv2d(dim, conf.match_channels, 1), nn.ReLU(inplace=True),
                                         nn.Conv2d(conf.match_channels, conf.match_channels, 3, padding=1))
                           if conf.match_channels else None)
        self.decoder = QueryGuidedDecoder(conf.change_channels, encoder.stride, conf.decoder_widths,
                                          guide_channels=7 if conf.pixel_residual else 3)

    def flow_size(self, input_size: int) -> int:
        """The side of the pixel flows (and of the pixel residual) for ``input_size``² frames."""
        return input_size // self.conf.residual_scale

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """(T, 3, S, S) normalised frames → (T, D, S/p, S/p) patch tokens."""
        return self.encoder(images)

    def match(self, tokens_query: torch.Tensor, tokens_ref: torch.Tensor):
        """Stage 1: A, P_frame and the candidate sets."""
        use_token = self.switches.alignment_token
        A, P = self.alignment(self.alignment.descriptors(tokens_query, use_token),
                              self.alignment.descriptors(tokens_ref, use_token))
        cconf = dataclasses.replace(self.conf.candidates, top1_only=self.switches.top1_only)
        return A, P, candidate_sets(P, A, cconf)

    def change_logits(self, tokens_query: torch.Tensor, tokens_ref: torch.Tensor, query_images: torch.Tensor,
                      candidates: list[list[int]], matching: torch.Tensor,
                      ref_images: torch.Tensor | None = None, prior: PriorFn | None = None) -> torch.Tensor:
        """Stages 2-3 for query frames i (tokens_query[i], candidates[i], matching[i]); the
        reference frames (``ref_images``, aligned with ``tokens_ref``) only with ``pixel_residual``,
        the prior flow (for positions in these arguments) only with ``prior_flow``."""
        return self._change(tokens_query, tokens_ref, query_images, candidates, matching, ref_images, prior)[0]

    def _change(self, tokens_query, tokens_ref, query_images, candidates, matching, ref_images, prior):
        c = self.conf
        scale = c.residual_scale
        size = (query_images.shape[-2] // scale, query_images.shape[-1] // scale)  # of the pixel flows
        stride = self.encoder.stride // scale  # a token's side in those pixels
        qi = torch.tensor([i for i, cand in enumerate(candidates) for _ in cand], device=tokens_query.device)
        si = torch.tensor([s for cand in candidates for s in cand], device=tokens_query.device)
        eq, er = tokens_query[qi], tokens_ref[si]
        if self.match_proj is not None:  # projected once per frame used (the predictor passes every reference frame)
            used, inverse = torch.unique(si, return_inverse=True)
            mq, mr = self.match_proj(tokens_query)[qi], self.match_proj(tokens_ref[used])[inverse]
        else:
            mq, mr = eq, er
        prior_px = prior_tokens = start = None
        if c.prior_flow:
            if prior is None:
                raise ValueError("this model refines a classical prior flow (prior_flow): pass prior=FlowPrior(...)")
            prior_px = prior(qi.cpu().numpy(), si.cpu().numpy()).to(tokens_query.device)
            if prior_px.shape[-2:] != size:
                prior_px = to_pixels(prior_px, size, size[-1] / prior_px.shape[-1])
            start = prior_tokens = to_tokens(prior_px, stride)
        elif c.coarse_levels:
            start = coarse_displacement(mq, mr, c.window, c.coarse_levels, c.patch_temperature)
        if start is not None:
            P_patch = local_correlation(mq, warp(mr, start), c.window, c.patch_temperature)
            disp = start + expected_displacement(P_patch, c.window)
        else:
            P_patch = local_correlation(mq, mr, c.window, c.patch_temperature)
            disp = expected_displacement(P_patch, c.window)
        features = self.change_head(eq, warp(er, disp)).float()
        weight = torch.ones(len(qi), 1, *features.shape[-2:], device=features.device)
        if self.switches.patch_confidence:
            weight = weight * patch_confidence(P_patch, c.c_peak, c.c_entropy)
        if self.switches.frame_confidence:
            weight = weight * matching[qi, si].float()[:, None, None, None]
        guide = query_images
        if c.pixel_residual:
            if ref_images is None:
                raise ValueError("this model's decoder needs the reference frames (pixel_residual): pass ref_images")
            flow = (to_pixels(disp, size, stride) if prior_px is None
                    else prior_px + to_pixels(disp - prior_tokens, size, stride))
            residual = pixel_residual(query_images, ref_images, flow, weight, qi, si, c.fusion_eps, scale)
            guide = torch.cat([query_images, residual.to(query_images.dtype)], 1)
        return self.decoder(fuse(features, weight, qi, len(candidates), c.fusion_eps), guide), disp, prior_tokens

    def forward(self, ref_images: torch.Tensor, query_images: torch.Tensor, prior: PriorFn | None = None) -> VSCDOutput:
        # one encoder batch: in training, batch-norm statistics are then shared by both videos (encoded
        # apart, each video's lighting would be normalised away, which inference does not do)
        tokens = self.encode(torch.cat([ref_images, query_images]))
        return self.forward_tokens(tokens[: len(ref_images)], tokens[len(ref_images):], query_images, ref_images,
                                   prior)

    def forward_tokens(self, tokens_ref: torch.Tensor, tokens_query: torch.Tensor, query_images: torch.Tensor,
                       ref_images: torch.Tensor | None = None, prior: PriorFn | None = None) -> VSCDOutput:
        """Stages 1-3 from patch tokens (a frozen encoder's tokens can be computed once and cached)."""
        A, P, cands = self.match(tokens_query, tokens_ref)
        logits, disp, prior_tokens = self._change(tokens_query, tokens_ref, query_images, cands, P, ref_images, prior)
        return VSCDOutput(logits, A, P, cands, disp, prior_tokens)
