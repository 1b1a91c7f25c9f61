"""Every ``python -m physiflow.bench NAME`` and ``python -m physiflow.eval NAME`` runs at a tiny size and writes
the figures that the README and the issues name; every public name the docs mention imports."""

import importlib
import json
import re
from pathlib import Path

import pytest

from physiflow.bench.__main__ import main as bench

ROOT = Path(__file__).resolve().parents[1]
REFERENCE_G1 = ROOT.parent / "shared" / "reference" / "unitree_g1" / "g1_29dof.xml"
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "physiflow" / "checkpoints" / "README.md"]

TINY_BENCHMARKS = {
    "env": (["--steps", "2", "--batch", "2", "--renders", "1", "--train-batches", "1"],
            ["env_steps_per_s", "raw_physics_steps_per_s", "ratio", "train_env_ratio", "render_ms_pair"]),
    "cvae": (["--repeats", "1", "--train-steps", "1"], ["prior_ms_tiny", "prior_ms_vitb16", "train_steps_per_s_tiny"]),
    "motion": (["--envs", "8", "--frames", "50", "--repeats", "1"], ["fk_torch_frames_per_s", "lookup_ms_8_envs"]),
    "robot": (["--seconds", "0.05", "--repeats", "1"], ["physiflow_standing_steps_per_s", "speedup_standing"]),
    "tracker": (["--envs", "2", "--steps", "4", "--iterations", "1", "--latency-steps", "2"],
                ["train_fps_before", "train_fps", "train_speedup", "env_fps", "ratio", "student_step_ms"]),
    "ego_view": (["--episodes", "1", "--pitches", "30", "--fovys", "90"],
                 ["mount_pitch_deg", "mount_fovy_deg", "share[pitch=30,fovy=90]"]),
    "physics": (["--steps", "20", "--repeats", "1"],
                ["steps_per_s_full", "steps_per_s_pairs", "steps_per_s_pairs_fast_solver"]),
}


@pytest.mark.parametrize("name", sorted(TINY_BENCHMARKS))
def test_benchmark_runs_tiny_and_writes_its_named_figures(name, tmp_path):
    args, keys = TINY_BENCHMARKS[name]
    if name == "robot":  # the speedup needs Unitree's MJCF beside the checkout (absent in a bare clone)
        args = [*args, "--reference", str(REFERENCE_G1)]
        keys = keys if REFERENCE_G1.is_file() else [k for k in keys if not k.startswith("speedup")]
    out = tmp_path / f"{name}.json"
    assert bench([name, *args, "--json", str(out)]) == 0
    figures = json.loads(out.read_text())["figures"]
    missing = [k for k in keys if k not in figures]
    assert not missing, f"{name}: {missing} not among {sorted(figures)}"
    assert all(figures[k] > 0 for k in keys), {k: figures[k] for k in keys}


def test_pipeline_benchmark_runs_tiny(tmp_path):
    out = tmp_path / "pipeline.json"
    assert bench(["pipeline", "--steps", "2", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["figures"]["realtime_factor_compact"] > 0


def test_backends_benchmark_runs_or_names_its_missing_extra(tmp_path):
    pytest.importorskip("mujoco_warp", reason="the backends benchmark needs the warp extra: physiflow[warp]")
    out = tmp_path / "backends.json"
    assert bench(["backends", "--envs", "2", "--steps", "2", "--rate-steps", "2", "--json", str(out)]) == 0
    assert "warp_obs_max_abs_diff" in json.loads(out.read_text())["figures"]


def _documented_names() -> list[tuple[str, str | None]]:
    """``(module, name)`` for each ``from physiflow... import a, b`` line and each backticked dotted
    ``physiflow.x.y`` in the docs (``name`` None: the whole path is a module or an attribute path)."""
    found = []
    for doc in DOCS:
        text = doc.read_text()
        imports = re.findall(r"from (physiflow[\w.]*) import \(([^)]*)\)", text)  # parenthesised, several lines
        imports += re.findall(r"^\s*from (physiflow[\w.]*) import ([\w, ]+)", text, flags=re.M)
        for module, names in imports:
            found += [(module, n.strip()) for n in names.replace("\n", ",").split(",") if n.strip()]
        found += [(path, None) for path in re.findall(r"`(physiflow(?:\.\w+)+)", text)]
    return sorted(set(found), key=str)


def _resolve(path: str):
    """The module or attribute a dotted ``path`` names (the longest importable module, then attributes)."""
    parts = path.split(".")
    for cut in range(len(parts), 0, -1):
        try:
            target = importlib.import_module(".".join(parts[:cut]))
        except ModuleNotFoundError:
            continue
        for attribute in parts[cut:]:
            target = getattr(target, attribute)
        return target
    raise ModuleNotFoundError(path)


def test_every_public_name_the_docs_mention_imports():
    names = _documented_names()
    assert len(names) > 20
    broken = []
    for module, name in names:
        try:
            target = _resolve(module)
            if name is not None:
                getattr(target, name)
        except (ImportError, AttributeError) as error:
            broken.append(f"{module}{'' if name is None else ' import ' + name}: {error}")
    assert not broken, broken
