"""The bundled promptable segmenter (torch): image encoder, prompt encoder, mask decoder.
Knows nothing of files or ONNX; ``annotator.segment.export`` wraps it in SAM v1's contract."""
