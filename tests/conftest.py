"""Shared fixtures: the read-only ../shared folder (reference model, real motion clips)."""

import os
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")  # before any test module imports dm_control (physiflow sets it too, later)

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
REFERENCE_G1 = SHARED / "reference" / "unitree_g1" / "g1_29dof.xml"
G1_MOVES = SHARED / "reference" / "motions" / "g1_moves"


def _require(path: Path, what: str) -> Path:
    if not path.exists():
        pytest.skip(f"{what} absent (expected at ../shared/{path.relative_to(SHARED)})")
    return path


@pytest.fixture(scope="session")
def reference_g1_path() -> Path:
    return _require(REFERENCE_G1, "Unitree's reference G1 MJCF is")


@pytest.fixture(scope="session")
def g1_moves_dir() -> Path:
    return _require(G1_MOVES, "real G1 motion clips are")
