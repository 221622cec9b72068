"""What of a predicted mask can belong to the prompted object (post-processing of the decoder's
output, as SAM-based labelling tools do it; ``Predictor(restrict=False)`` turns it off), and the
whole post-processing in one place (``postprocess``: these rules, then the boundary refinement of
``annotator.segment.refine``).

A promptable segmenter sometimes adds a second region far from the prompt: a same-coloured thing
elsewhere in the frame (on real desks: a red tag on a bin a third of the frame away from a red
mug's box). Two rules remove it:

* a **box** prompt: nothing outside the box grown by ``BOX_MARGIN`` of its size per side belongs
  to the object (a person drew the box around all of it);
* **clicks** without a box: only the connected regions that hold a positive click are kept (the
  region nearest to a positive click where none holds one: a click just off a thin object).

Negative clicks and a previous mask alone constrain nothing. The low-res logits are left as the
model made them (they are its state, fed back as ``mask_input``).
"""

from __future__ import annotations

import cv2
import numpy as np

from annotator.segment import refine

BOX_MARGIN = 0.05


def grow(box, margin: float, size: tuple[int, int]) -> tuple[float, float, float, float]:
    """``box`` grown by ``margin`` of its width and height per side, clipped to an image of ``size`` (width,
    height)."""
    x0, y0, x1, y1 = (float(v) for v in box)
    dx, dy = margin * (x1 - x0), margin * (y1 - y0)
    w, h = size
    return max(0.0, x0 - dx), max(0.0, y0 - dy), min(float(w), x1 + dx), min(float(h), y1 + dy)


def grown_box(box, margin: float, size: tuple[int, int]) -> tuple[int, int, int, int]:
    """Integer pixel bounds (x0, y0, x1, y1; x1, y1 exclusive) of ``grow(box, margin, size)``, rounded outward."""
    x0, y0, x1, y1 = grow(box, margin, size)
    w, h = size
    return int(np.floor(x0)), int(np.floor(y0)), min(w, int(np.ceil(x1)) + 1), min(h, int(np.ceil(y1)) + 1)


def outside_box_share(mask: np.ndarray, box, margin: float = BOX_MARGIN) -> float:
    """The share of a mask's pixels outside ``box`` grown by ``margin``: the leak a box rules out."""
    total = int(mask.sum())
    if not total:
        return 0.0
    x0, y0, x1, y1 = grown_box(box, margin, (mask.shape[1], mask.shape[0]))
    return 1.0 - int(mask[y0:y1, x0:x1].sum()) / total


def restrict(mask: np.ndarray, box=None, points=None, labels=None) -> np.ndarray:
    """``mask`` (H, W) bool without what the prompt rules out (see the module's rules)."""
    if box is not None:
        x0, y0, x1, y1 = grown_box(box, BOX_MARGIN, (mask.shape[1], mask.shape[0]))
        out = np.zeros_like(mask)
        out[y0:y1, x0:x1] = mask[y0:y1, x0:x1]
        return out
    if points is None or labels is None or not mask.any():
        return mask
    positive = np.asarray(points, np.float32).reshape(-1, 2)[np.asarray(labels).reshape(-1) == 1]
    if not len(positive):
        return mask
    count, regions = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    if count <= 2:  # background and one region: nothing to remove
        return mask
    h, w = mask.shape
    xy = np.clip(np.round(positive).astype(int), 0, [w - 1, h - 1])
    hit = {int(r) for r in regions[xy[:, 1], xy[:, 0]] if r}
    if not hit:  # no click on the mask: the region of the mask pixel nearest to a click
        ys, xs = np.nonzero(mask)
        k = int(np.argmin(np.min((xs[:, None] - xy[None, :, 0]) ** 2 + (ys[:, None] - xy[None, :, 1]) ** 2, axis=1)))
        hit = {int(regions[ys[k], xs[k]])}
    return np.isin(regions, sorted(hit))


def refined(mask: np.ndarray, image: np.ndarray, box=None, points=None, labels=None) -> np.ndarray:
    """A restricted ``mask`` with its boundary moved to the edges of ``image`` (``refine.grabcut``), restricted
    again (the refined boundary may cross the box's margin)."""
    return restrict(refine.grabcut(image, mask, points, labels), box, points, labels)


def postprocess(mask: np.ndarray, box=None, points=None, labels=None, image: np.ndarray | None = None) -> np.ndarray:
    """What users get of a predicted mask: ``restrict``-ed to the prompt, then, given the ``image``,
    ``refined``."""
    mask = restrict(mask, box, points, labels)
    return mask if image is None else refined(mask, image, box, points, labels)
