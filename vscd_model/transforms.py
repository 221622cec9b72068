"""The one place frames and masks change resolution and normalisation.

Frames are resized (not letterboxed) to the model's square input, as the paper resizes to
1024², and normalised with the ImageNet mean/std (SAM's own pixel statistics); probability maps
go back to the frame's size bilinearly."""

from __future__ import annotations

import cv2
import numpy as np
import torch

from annotator.segment.transforms import SAM_MEAN, SAM_STD

_MEAN, _STD = (torch.tensor(v, dtype=torch.float32).view(1, 3, 1, 1) for v in (SAM_MEAN, SAM_STD))


def resize_frames(frames, size: int) -> np.ndarray:
    """RGB uint8 frames (any sizes) → (T, size, size, 3) uint8."""
    return np.stack([cv2.resize(f, (size, size), interpolation=cv2.INTER_AREA) for f in frames])


def resize_masks(masks, size: int) -> np.ndarray:
    """Binary masks → (T, size, size) float32 area coverage in [0, 1]."""
    return np.stack([cv2.resize(m.astype(np.float32), (size, size), interpolation=cv2.INTER_AREA) for m in masks])


def to_tensor(frames: np.ndarray) -> torch.Tensor:
    """(T, S, S, 3) uint8 → (T, 3, S, S) normalised float32."""
    x = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).contiguous().float()
    return x.sub_(_MEAN).div_(_STD)  # NCHW first: broadcasting over the permuted layout is 6x slower


def to_frame_size(prob: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(S, S) probabilities → (H, W) at the frame's (width, height)."""
    return cv2.resize(prob.astype(np.float32), tuple(size), interpolation=cv2.INTER_LINEAR)
