"""Benchmarks run end to end on tiny settings (their figures are measured by ``python -m physiflow.bench``)."""

import json

from physiflow.bench.__main__ import main


def test_flow_benchmark_writes_every_named_figure_and_reuses_its_trained_generators(tmp_path):
    args = ["flow", "--train-steps", "2", "--seeds", "1", "--repeats", "1", "--rollout-chunks", "2",
            "--held-out-seeds", "1", "--rollout-seeds", "2", "--checkpoint-dir", str(tmp_path / "models")]
    assert main([*args, "--json", str(tmp_path / "first.json")]) == 0
    figures = json.loads((tmp_path / "first.json").read_text())["figures"]
    for key in ("fm_chunk_ms", "ddpm_chunk_ms", "ar_chunk_ms", "fm_vs_ddpm", "fm_vs_ar"):
        assert figures[key] > 0, key
    for name in ("fm", "fm_fused", "fm_cool", "fm_white", "fm_white_fused", "ddpm", "ddpm_fused", "ddim"):
        assert figures[f"{name}_tv_vs_ar"] == figures[f"{name}_tv"] / figures["ar_tv"]
        assert figures[f"{name}_tv_vs_ground_truth"] == figures[f"{name}_tv"] / figures["ground_truth_tv"]
        assert figures[f"{name}_jerk"] >= 0 and figures[f"{name}_jerk_std"] >= 0
    assert figures["fm_tv_std"] > 0, "noise seeds differ"
    assert figures["ar_tv_std"] == 0, "AR is deterministic"
    saved = sorted(p.name for p in (tmp_path / "models").iterdir())
    assert saved == [f"{label}_steps2_seeds1.safetensors" for label in ("ar", "ddpm", "fm", "fm_white")]
    (tmp_path / "models" / "ddpm_steps2_seeds1.safetensors").unlink()  # retrained, identically (seeded)
    assert main([*args, "--json", str(tmp_path / "again.json")]) == 0
    again = json.loads((tmp_path / "again.json").read_text())["figures"]
    for key in ("fm_tv", "fm_white_jerk", "ddpm_tv", "ar_jerk", "fm_cool_fused_tv"):
        assert again[key] == figures[key], key


def test_cli_usage_errors_exit_2_before_any_work(tmp_path, capsys):
    import subprocess
    import sys

    import pytest

    for args, message in (
        (["env", "--steps", "0"], "--steps: must be > 0"),
        (["tracker", "--envs", "-1"], "--envs: must be > 0"),
        (["robot", "--seconds", "0"], "--seconds: must be a finite number > 0"),
        (["env", "--json", str(tmp_path)], "is a folder"),
    ):
        with pytest.raises(SystemExit) as exit_info:
            main([*args, "--json", str(tmp_path / "x.json")] if "--json" not in args else args)
        assert exit_info.value.code == 2 and message in capsys.readouterr().err
    probe = ("import runpy, sys\nsys.argv = ['x', '--help']\ntry:\n"
             "    runpy.run_module(sys.argv0, run_name='__main__')\nexcept SystemExit:\n    pass\n"
             "print(sorted(m for m in ('torch', 'mujoco', 'transformers') if m in sys.modules))")
    for module in ("physiflow.bench", "physiflow.eval"):  # --help answers without importing the heavy libraries
        done = subprocess.run([sys.executable, "-c", probe.replace("sys.argv0", repr(module))], capture_output=True,
                              text=True)
        assert "usage:" in done.stdout and done.stdout.strip().endswith("[]"), (module, done.stdout, done.stderr)
