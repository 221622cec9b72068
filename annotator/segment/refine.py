"""Boundary refinement of a predicted mask with the image's colours (post-processing of the decoder's
output; ``Predictor(refine=False)`` turns it off).

A promptable segmenter's masks come from low-resolution logits (256² for a 1024² input) upsampled,
so their boundary is a few pixels off the object's edge, and on an object of 60–100 px those
pixels are a large share of its IoU. OpenCV's GrabCut (colour models of object and background,
a graph cut along the image's edges) places the boundary at the pixel, initialised from the
model's mask: a band of ``BAND`` px on either side of the mask's boundary is left to the cut; the
mask's interior is sure object and everything beyond the band sure background; positive clicks
are sure object, negative clicks sure background. The cut only moves the boundary within the band,
so it cannot add a far region or lose the object.

Settings chosen on validation frames (``annotate synth`` seeds 2 000 000… ``default`` and
2 500 000… ``hard``, never the test seeds): band 2–8 px and 1–5 iterations, see the model card.
"""

from __future__ import annotations

import cv2
import numpy as np

BAND = 3  # px on either side of the mask's boundary that the cut may move
ITERATIONS = 3
CONTEXT = 0.3  # the window the colour models see: the mask's box grown by this share of its size (+8 px)
CLICK_RADIUS = 2  # px around a click held as sure object / background


def grabcut(image: np.ndarray, mask: np.ndarray, points=None, labels=None) -> np.ndarray:
    """``mask`` (H, W) bool with its boundary moved to the edges of ``image`` (RGB uint8); an empty
    mask, or one the band covers whole, is returned as it is."""
    ys, xs = np.nonzero(mask)
    if not len(xs):
        return mask
    h, w = mask.shape
    x0, y0, x1, y1 = xs.min(), ys.min(), xs.max() + 1, ys.max() + 1
    pad = int(CONTEXT * max(x1 - x0, y1 - y0)) + 8
    wx0, wy0, wx1, wy1 = max(0, x0 - pad), max(0, y0 - pad), min(w, x1 + pad), min(h, y1 + pad)
    inside = mask[wy0:wy1, wx0:wx1].astype(np.uint8)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * BAND + 1, 2 * BAND + 1))
    sure = cv2.erode(inside, kernel)
    if not sure.any():  # thinner than the band: no colours known to be the object's
        return mask
    trimap = np.full(inside.shape, cv2.GC_BGD, np.uint8)
    trimap[cv2.dilate(inside, kernel) > 0] = cv2.GC_PR_BGD
    trimap[inside > 0] = cv2.GC_PR_FGD
    trimap[sure > 0] = cv2.GC_FGD
    if points is not None and labels is not None:
        for (x, y), label in zip(np.asarray(points, np.float32).reshape(-1, 2), np.asarray(labels).reshape(-1)):
            if label in (0, 1):
                cv2.circle(trimap, (int(round(x)) - wx0, int(round(y)) - wy0), CLICK_RADIUS,
                           int(cv2.GC_FGD if label == 1 else cv2.GC_BGD), -1)
    crop = np.ascontiguousarray(image[wy0:wy1, wx0:wx1])  # the colour models do not mind RGB for BGR
    models = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    cv2.setRNGSeed(0)  # the colour models start from k-means: the same mask for the same input, in any order
    cv2.grabCut(crop, trimap, None, *models, ITERATIONS, cv2.GC_INIT_WITH_MASK)
    out = np.zeros_like(mask)
    out[wy0:wy1, wx0:wx1] = (trimap == cv2.GC_FGD) | (trimap == cv2.GC_PR_FGD)
    return out
