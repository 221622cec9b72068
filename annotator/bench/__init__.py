"""Benchmarks that print figures (``annotate bench ...``)."""
