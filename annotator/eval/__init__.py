"""Evaluation harnesses: each component against exact ground truth (``annotate eval ...``)."""
