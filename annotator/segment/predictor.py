"""The predictor: set an image once (its embedding is cached), then predict many prompts; the masks
it returns are cut to what the prompt allows unless made with ``restrict=False``, and their boundaries
refined on the image's edges unless made with ``refine=False`` (``prompt_region.postprocess``)."""

from __future__ import annotations

import numpy as np

from dataclasses import replace

from annotator.segment import prompt_region
from annotator.segment.onnx_models import Embedding, OnnxSegmenter, Prediction, Prompt, load_segmenter


class Predictor:
    def __init__(self, model: OnnxSegmenter | str = "bundled", restrict: bool = True, refine: bool = True):
        self.model = load_segmenter(model) if isinstance(model, str) else model
        self.restrict, self.refine = restrict, refine and restrict  # raw masks are raw
        self._state: tuple[Embedding, np.ndarray | None] | None = None

    def set_image(self, image: np.ndarray) -> None:
        """RGB uint8 (H, W, 3)."""
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"expected an RGB uint8 image, got {image.dtype} {image.shape}")
        self._state = self.model.embed(image), image if self.refine else None  # only the refinement reads it

    @property
    def embedding(self) -> tuple[Embedding, np.ndarray | None]:
        """The current image's embedding (with the image where the refinement reads it), to set again later
        with ``set_embedding`` instead of re-encoding."""
        return self._require()

    def set_embedding(self, embedding: tuple[Embedding, np.ndarray | None]) -> None:
        self._state = embedding

    @property
    def image_size(self) -> tuple[int, int]:
        return self._require()[0].original_size

    def multimask_for(self, box=None) -> bool:
        """Whether a prompt is best answered by the three multimask outputs: clicks alone, unless the
        model's single-mask output is the better answer (``OnnxSegmenter.clicks_single_mask``); a box
        is unambiguous."""
        return box is None and not self.model.clicks_single_mask

    def predict(self, point_coords=None, point_labels=None, box=None, mask_input=None,
                multimask_output: bool = True) -> Prediction:
        """Masks (K, H, W), predicted IoU (K,) and low-res logits (K, 256, 256) for one prompt;
        coordinates in image pixels (x, y). K = 3 with ``multimask_output``, else 1."""
        prompt = Prompt(point_coords, point_labels, box, mask_input)
        return self.predict_batch([prompt], multimask_output)[0]

    def best_mask(self, box=None, points=(), labels=()) -> tuple[np.ndarray, float]:
        """The one mask a box or clicks (plain coordinates, image pixels) get, and its predicted IoU: the best of
        the multimask outputs where :meth:`multimask_for` says so, else the single mask."""
        prompt = Prompt.of(box, points, labels)
        pred = self.predict(prompt.points, prompt.labels, prompt.box, multimask_output=self.multimask_for(prompt.box))
        return pred.masks[pred.best], float(pred.scores[pred.best])

    def predict_batch(self, prompts: list[Prompt], multimask_output: bool = True) -> list[Prediction]:
        embedding, image = self._require()
        predictions = self.model.decode(embedding, prompts, multimask_output)
        if not self.restrict:
            return predictions
        return [replace(pred, masks=np.stack([prompt_region.postprocess(m, p.box, p.points, p.labels, image)
                                              for m in pred.masks])) for pred, p in zip(predictions, prompts)]

    def _require(self) -> tuple[Embedding, np.ndarray | None]:
        if self._state is None:
            raise RuntimeError("call set_image first")
        return self._state
