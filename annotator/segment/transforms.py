"""Image and coordinate transforms of the SAM family: the one place they live.

SAM v1 / MobileSAM (and the bundled model): resize so the longest side is ``target`` (round half
up), pad bottom/right to ``target``². SAM2: stretch to ``target``² (aspect not kept).
Coordinates are pixel positions (x, y) in the original image, OpenCV convention.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

SAM_MEAN = np.array([123.675, 116.28, 103.53], np.float32)
SAM_STD = np.array([58.395, 57.12, 57.375], np.float32)
IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)


@dataclass(frozen=True)
class ResizeLongestSide:
    """SAM v1's transform: scale so that max(H, W) = target, keep the aspect, pad bottom/right."""

    target: int = 1024

    def resized_size(self, h: int, w: int) -> tuple[int, int]:
        scale = self.target / max(h, w)
        return int(h * scale + 0.5), int(w * scale + 0.5)

    def apply_image(self, image: np.ndarray) -> np.ndarray:
        """RGB uint8 (H, W, 3) → normalised, padded CHW float32 (1, 3, target, target)."""
        h, w = image.shape[:2]
        nh, nw = self.resized_size(h, w)
        resized = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_LINEAR)
        out = np.zeros((1, 3, self.target, self.target), np.float32)
        inside = out[0, :, :nh, :nw]  # written in place, channels first (5x faster than converting a copy)
        np.subtract(resized.transpose(2, 0, 1), SAM_MEAN[:, None, None], out=inside, dtype=np.float32)
        np.divide(inside, SAM_STD[:, None, None], out=inside)
        return out

    def apply_image_unpadded(self, image: np.ndarray) -> np.ndarray:
        """RGB → resized float32 (nh, nw, 3) on 0–255: samexporter's ``--use-preprocess`` input."""
        h, w = image.shape[:2]
        nh, nw = self.resized_size(h, w)
        return cv2.resize(image, (nw, nh), interpolation=cv2.INTER_LINEAR).astype(np.float32)

    def postprocess_masks(self, low_res: np.ndarray, original_size: tuple[int, int]) -> np.ndarray:
        """(K, 256, 256) logits → (K, H, W) logits as SAM's export computes them: bilinear to target², crop the
        unpadded part, bilinear to the image size."""
        h, w = original_size
        nh, nw = self.resized_size(h, w)
        return np.stack([cv2.resize(cv2.resize(m, (self.target, self.target), interpolation=cv2.INTER_LINEAR)
                                    [:nh, :nw], (w, h), interpolation=cv2.INTER_LINEAR) for m in low_res])

    def apply_coords(self, coords: np.ndarray, original_size: tuple[int, int]) -> np.ndarray:
        h, w = original_size
        nh, nw = self.resized_size(h, w)
        c = np.asarray(coords, np.float32).copy()
        c[..., 0] *= nw / w
        c[..., 1] *= nh / h
        return c


@dataclass(frozen=True)
class Stretch:
    """SAM2's transform: plain resize to target × target."""

    target: int = 1024

    def apply_image(self, image: np.ndarray) -> np.ndarray:
        resized = cv2.resize(image, (self.target, self.target), interpolation=cv2.INTER_LINEAR)
        x = (resized.astype(np.float32) / 255.0 - IMAGENET_MEAN) / IMAGENET_STD
        return x.transpose(2, 0, 1)[None]

    def apply_coords(self, coords: np.ndarray, original_size: tuple[int, int]) -> np.ndarray:
        h, w = original_size
        c = np.asarray(coords, np.float32).copy()
        c[..., 0] *= self.target / w
        c[..., 1] *= self.target / h
        return c

    @staticmethod
    def postprocess_masks(low_res: np.ndarray, original_size: tuple[int, int]) -> np.ndarray:
        h, w = original_size
        return np.stack([cv2.resize(m, (w, h), interpolation=cv2.INTER_LINEAR) for m in low_res])
