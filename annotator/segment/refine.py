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
ITERATIONS = 1  # as good as 3 on the validation frames (model card) at half the cost
CONTEXT = 0.3  # the window the colour models see: the mask's box grown by this share of its size (+8 px)
CLICK_RADIUS = 2  # px around a click held as sure object / background
MAX_WINDOW_PX = 320 * 320  # a larger window is cut at a smaller scale: GrabCut's cost grows with the window


def grabcut(image: np.ndarray, mask: np.ndarray, points=None, labels=None) -> np.ndarray:
    """``mask`` (H, W) bool with its boundary moved to the edges of ``image`` (RGB uint8); an empty
    mask, or one the band covers whole, is returned as it is. A window over ``MAX_WINDOW_PX`` (a large object)
    is cut at a scale that brings it to that size, and the result kept within the band's reach at full size."""
    ys, xs = np.nonzero(mask)
    if not len(xs):
        return mask
    h, w = mask.shape
    x0, y0, x1, y1 = xs.min(), ys.min(), xs.max() + 1, ys.max() + 1
    pad = int(CONTEXT * max(x1 - x0, y1 - y0)) + 8
    wx0, wy0, wx1, wy1 = max(0, x0 - pad), max(0, y0 - pad), min(w, x1 + pad), min(h, y1 + pad)
    inside = mask[wy0:wy1, wx0:wx1].astype(np.uint8)
    crop = np.ascontiguousarray(image[wy0:wy1, wx0:wx1])  # the colour models do not mind RGB for BGR
    scale = min(1.0, float(np.sqrt(MAX_WINDOW_PX / inside.size)))
    clicks = []
    if points is not None and labels is not None:
        at = (lambda x, y: (int(round(x)) - wx0, int(round(y)) - wy0)) if scale == 1.0 else \
            (lambda x, y: (int(round((x - wx0) * scale)), int(round((y - wy0) * scale))))
        clicks = [(*at(x, y), label) for (x, y), label in
                  zip(np.asarray(points, np.float32).reshape(-1, 2), np.asarray(labels).reshape(-1)) if label in (0, 1)]
    if scale == 1.0:
        cut = _cut(crop, inside, clicks)
        if cut is None:
            return mask
    else:
        size = (max(1, round(inside.shape[1] * scale)), max(1, round(inside.shape[0] * scale)))
        small = _cut(cv2.resize(crop, size, interpolation=cv2.INTER_AREA),
                     cv2.resize(inside, size, interpolation=cv2.INTER_NEAREST), clicks)
        if small is None:
            return mask
        up = cv2.resize(small.astype(np.float32), inside.shape[::-1], interpolation=cv2.INTER_LINEAR) > 0.5
        reach = 2 * int(np.ceil(BAND / scale)) + 1  # the band, at full size
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (reach, reach))
        cut = (up | (cv2.erode(inside, kernel) > 0)) & (cv2.dilate(inside, kernel) > 0)
    out = np.zeros_like(mask)
    out[wy0:wy1, wx0:wx1] = cut
    return out


def _cut(crop: np.ndarray, inside: np.ndarray, clicks: list[tuple[int, int, int]]) -> np.ndarray | None:
    """GrabCut of one window from the mask ``inside`` (uint8): the band of ``BAND`` px either side of its boundary
    left to the cut, clicks (x, y, label) held; None where the mask is thinner than the band."""
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * BAND + 1, 2 * BAND + 1))
    sure = cv2.erode(inside, kernel)
    if not sure.any():  # thinner than the band: no colours known to be the object's
        return None
    trimap = np.full(inside.shape, cv2.GC_BGD, np.uint8)
    trimap[cv2.dilate(inside, kernel) > 0] = cv2.GC_PR_BGD
    trimap[inside > 0] = cv2.GC_PR_FGD
    trimap[sure > 0] = cv2.GC_FGD
    for x, y, label in clicks:
        cv2.circle(trimap, (x, y), CLICK_RADIUS, int(cv2.GC_FGD if label == 1 else cv2.GC_BGD), -1)
    models = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    cv2.setRNGSeed(0)  # the colour models start from k-means: the same mask for the same input, in any order
    cv2.grabCut(crop, trimap, None, *models, ITERATIONS, cv2.GC_INIT_WITH_MASK)
    return (trimap == cv2.GC_FGD) | (trimap == cv2.GC_PR_FGD)
