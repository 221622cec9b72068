"""Promptable segmentation: ONNX adapters for the SAM family and the bundled model.

    predictor = Predictor("bundled")       # or a folder / file of a SAM v1 or SAM2 ONNX export
    predictor.set_image(rgb)
    pred = predictor.predict(box=[x0, y0, x1, y1])
    mask = pred.masks[pred.best]
"""

from annotator.segment.onnx_models import Prediction, Prompt, load_segmenter
from annotator.segment.predictor import Predictor

__all__ = ["Prediction", "Predictor", "Prompt", "load_segmenter"]
