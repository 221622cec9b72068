"""Pipelines on generated pairs."""
