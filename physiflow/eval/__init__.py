"""Evaluations: ``python -m physiflow.eval NAME ...``."""

from pathlib import Path

CHECKPOINTS = Path(__file__).resolve().parents[1] / "checkpoints"
SHIPPED_STUDENT = CHECKPOINTS / "tracker_student.safetensors"
"""The shipped student tracker (the default of every evaluation that needs a tracker)."""
SHIPPED_SYSTEM = CHECKPOINTS / "system"
"""The shipped system folder (``PhysiFlowSystem.load()`` without an argument; the default of ``eval tasks``)."""
