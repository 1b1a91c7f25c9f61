"""Shared fixtures: the read-only ../shared folder (reference model, real motion clips)."""

from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
REFERENCE_G1 = SHARED / "reference" / "unitree_g1" / "g1_29dof.xml"


@pytest.fixture(scope="session")
def reference_g1_path() -> Path:
    if not REFERENCE_G1.is_file():
        pytest.skip(f"Unitree's reference G1 MJCF is absent (expected at ../shared/{REFERENCE_G1.relative_to(SHARED)})")
    return REFERENCE_G1


G1_MOVES = SHARED / "reference" / "motions" / "g1_moves"


@pytest.fixture(scope="session")
def g1_moves_dir() -> Path:
    if not G1_MOVES.is_dir():
        pytest.skip(f"real G1 motion clips are absent (expected at ../shared/{G1_MOVES.relative_to(SHARED)})")
    return G1_MOVES
