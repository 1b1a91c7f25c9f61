"""Evaluations: ``python -m physiflow.eval NAME ...``."""

from pathlib import Path

SHIPPED_STUDENT = Path(__file__).resolve().parents[1] / "checkpoints" / "tracker_student.safetensors"
"""The shipped student tracker (the default of every evaluation that needs a tracker)."""
