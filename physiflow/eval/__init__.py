"""Evaluations: ``python -m physiflow.eval NAME ...``. The shipped paths are re-exported from their home,
:mod:`physiflow.checkpoints`."""

from physiflow.checkpoints import CHECKPOINTS, SHIPPED_STUDENT, SHIPPED_SYSTEM

__all__ = ["CHECKPOINTS", "SHIPPED_STUDENT", "SHIPPED_SYSTEM"]
