"""Scale-out on existing engines: torchrun + DistributedDataParallel (two CPU processes on gloo)."""

import json
import socket
import subprocess
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_torchrun_ddp_keeps_the_replicas_identical(tmp_path):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(_free_port()), str(ROOT / "examples" / "train_flow_ddp.py"), "--tiny", "--steps", "4",
           "--batch", "8", "--seeds", "1", "--out", str(tmp_path)]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env={"OMP_NUM_THREADS": "1",
                                                                                    **__import__("os").environ})
    assert result.returncode == 0, result.stderr[-3000:]
    ranks = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert [r["world_size"] for r in ranks] == [2, 2]
    assert ranks[0]["checksum"] == ranks[1]["checksum"]  # gradients were averaged: the replicas agree
    assert (tmp_path / "flow.safetensors").is_file()


def test_ray_collector_with_two_local_workers():
    import functools

    import pytest

    ray = pytest.importorskip("ray", reason="ray is physiflow's optional 'ray' extra")
    from torchrl.collectors.distributed import RayCollector

    from physiflow.data.motion_chunks import task_latents
    from physiflow.modules.hierarchy import (
        HierarchicalPolicy,
        KinematicController,
        ReferencePlanner,
        TaskIntent,
        hierarchical_scene_env,
    )

    policy = HierarchicalPolicy(intent=TaskIntent(task_latents()), planner=ReferencePlanner(),
                                controller=KinematicController())
    make = functools.partial(hierarchical_scene_env, mode="kinematic", scene_task="turn_left")
    collector = RayCollector([make, make], policy, frames_per_batch=10, total_frames=20, sync=True,
                             ray_init_config={"address": "local", "num_cpus": 2, "include_dashboard": False,
                                              "runtime_env": {"env_vars": {"MUJOCO_GL": "egl"}}},
                             remote_configs={"num_cpus": 1})
    batches = []
    try:
        for batch in collector:  # not list(collector): RayCollector.__len__ fails in torchrl 0.15
            batches.append(batch)
    finally:
        collector.shutdown()
        ray.shutdown()
    assert sum(b.numel() for b in batches) == 20
    assert all(torch.isfinite(b["action"]).all() for b in batches)
