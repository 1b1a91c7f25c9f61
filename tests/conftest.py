"""Shared fixtures: the read-only ../shared folder (reference model, real motion clips), tiny brains, the
examples as modules."""

import importlib.util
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
def load_example():
    """``load(name) -> module``: ``examples/{name}.py`` imported, so that a test calls its ``main`` and helpers."""

    def load(name: str):
        path = Path(__file__).resolve().parents[1] / "examples" / f"{name}.py"
        spec = importlib.util.spec_from_file_location(name, path)
        example = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(example)
        return example

    return load


@pytest.fixture(scope="session")
def reference_g1_path() -> Path:
    return _require(REFERENCE_G1, "Unitree's reference G1 MJCF is")


@pytest.fixture(scope="session")
def g1_moves_dir() -> Path:
    return _require(G1_MOVES, "real G1 motion clips are")


@pytest.fixture(scope="session")
def make_tiny_brains():
    """``make(latent=16, **intent_fields) -> (intent, flow, tracker)``: untrained brains small enough for a test
    (32 px views, config-built towers)."""
    import torch

    from physiflow.modules.flow import MotionFlowMatcher, MotionGeneratorConfig
    from physiflow.modules.intent import IntentCVAE, IntentCVAEConfig
    from physiflow.modules.tokenizer import WordTokenizer
    from physiflow.modules.tracker import MotionTracker, TrackerConfig

    def make(latent: int = 16, **intent_fields):
        torch.manual_seed(0)
        text = {"hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 1, "num_attention_heads": 2,
                "vocab_size": WordTokenizer().vocab_size, "max_position_embeddings": 16}
        vision = {"hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 1, "num_attention_heads": 2,
                  "patch_size": 16}
        intent = IntentCVAE(IntentCVAEConfig(latent_dim=latent, fusion_dim=32, fusion_layers=1, fusion_heads=2,
                                             image_size=32, vision_config=vision, text_config=text, **intent_fields))
        flow = MotionFlowMatcher(MotionGeneratorConfig(hidden_size=32, num_layers=1, num_heads=2, num_kv_heads=1,
                                                       head_dim=16, intermediate_size=64, time_embed_dim=16,
                                                       latent_dim=latent, sample_steps=2))
        return intent, flow, MotionTracker(TrackerConfig(student_dim=506, teacher_dim=755))

    return make
