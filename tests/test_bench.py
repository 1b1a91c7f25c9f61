"""Benchmarks run end to end on tiny settings (their figures are measured by ``python -m physiflow.bench``)."""

import json

from physiflow.bench.__main__ import main


def test_flow_benchmark_writes_every_named_figure(tmp_path):
    out = tmp_path / "flow.json"
    assert main(["flow", "--json", str(out), "--train-steps", "2", "--seeds", "1", "--repeats", "1",
                 "--rollout-chunks", "2"]) == 0
    figures = json.loads(out.read_text())["figures"]
    for key in ("fm_chunk_ms", "ddpm_chunk_ms", "ar_chunk_ms", "fm_vs_ddpm", "fm_vs_ar"):
        assert figures[key] > 0, key
    for name in ("fm", "fm_fused", "fm_cool", "fm_rank4", "fm_rank4_fused", "ddpm", "ddpm_fused"):
        assert figures[f"{name}_tv_vs_ar"] == figures[f"{name}_tv"] / figures["ar_tv"]
        assert figures[f"{name}_jerk"] >= 0
