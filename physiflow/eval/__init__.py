"""Evaluations: ``python -m physiflow.eval NAME ...``."""
