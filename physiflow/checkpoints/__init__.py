"""Where the shipped checkpoints live: the one home of their paths, below every layer that loads them."""

from pathlib import Path

CHECKPOINTS = Path(__file__).resolve().parent
"""The folder of the shipped checkpoints (inside the installed package)."""
SHIPPED_STUDENT = CHECKPOINTS / "tracker_student.safetensors"
"""The shipped student tracker (the default of every evaluation that needs a tracker)."""
SHIPPED_SYSTEM = CHECKPOINTS / "system"
"""The shipped system folder (``PhysiFlowSystem.load()`` without an argument; the default of ``eval tasks``)."""

__all__ = ["CHECKPOINTS", "SHIPPED_STUDENT", "SHIPPED_SYSTEM"]
