"""``motion`` benchmark: batched forward kinematics throughput and motion-library lookup latency."""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from physiflow.bench import BenchResult, latency_ms, positive_int, register
from physiflow.motion import MotionLibrary, synthesize
from physiflow.motion.kinematics import shared_model
from physiflow.robot.kinematics import TorchForwardKinematics, mujoco_forward_kinematics


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--envs", type=positive_int, default=4096, help="environments per library lookup")
    parser.add_argument("--frames", type=positive_int, default=20000, help="frames for the FK throughput")
    parser.add_argument("--repeats", type=positive_int, default=20, help="timed lookups (median reported)")
    parser.add_argument("--device", default="cpu")


@register("motion", _add_arguments)
def run(args: argparse.Namespace) -> BenchResult:
    """Batched FK frames/s (MuJoCo and torch) and MotionLibrary lookup latency for N envs."""
    torch.set_num_threads(1)
    clips = [synthesize(task, seed=0).clip for task in ("locomotion", "navigate_circle", "turn_around", "raise_arm")]
    qpos = np.concatenate([c.qpos for c in clips])
    qpos = np.resize(qpos, (args.frames, qpos.shape[1]))
    model = shared_model()
    start = time.perf_counter()
    mujoco_forward_kinematics(model, qpos)
    mujoco_fps = args.frames / (time.perf_counter() - start)
    fk = TorchForwardKinematics(model).to(args.device)
    q = torch.as_tensor(qpos, dtype=torch.float32, device=args.device)
    torch_ms = latency_ms(lambda: fk(q[:, :3], q[:, 3:7], q[:, 7:]), max(3, args.repeats // 4), warmup=1)["p50"]
    library = MotionLibrary(clips, device=args.device)
    gen = torch.Generator().manual_seed(0)
    ids, times = library.sample(args.envs, generator=gen)
    lookup_ms = latency_ms(lambda: library.lookup(ids, times), args.repeats, warmup=1)["p50"]
    future = times[:, None] + torch.arange(1, 11, device=times.device) * 0.02
    future_ms = latency_ms(lambda: library.lookup(ids, future, keys=("state",)), args.repeats, warmup=1)["p50"]
    sample_ms = latency_ms(lambda: library.sample(args.envs, generator=gen), args.repeats, warmup=1)["p50"]
    figures = {
        "fk_mujoco_frames_per_s": mujoco_fps,
        "fk_torch_frames_per_s": args.frames / (torch_ms / 1e3),
        f"lookup_ms_{args.envs}_envs": lookup_ms,
        f"lookup_10_future_states_ms_{args.envs}_envs": future_ms,
        f"sample_ms_{args.envs}_envs": sample_ms,
    }
    rows = [
        {"what": "FK, MuJoCo mj_kinematics loop", "batch": args.frames, "figure": mujoco_fps, "unit": "frames/s"},
        {"what": f"FK, torch ({args.device})", "batch": args.frames, "figure": figures["fk_torch_frames_per_s"],
         "unit": "frames/s"},
        {"what": "library lookup (interpolated, with bodies)", "batch": args.envs, "figure": lookup_ms, "unit": "ms"},
        {"what": "library lookup, 10 future 38-d states", "batch": args.envs, "figure": future_ms, "unit": "ms"},
        {"what": "library sample (adaptive bins)", "batch": args.envs, "figure": sample_ms, "unit": "ms"},
    ]
    notes = [f"1 torch thread; library of {len(clips)} synthesized clips, {library.num_frames} frames"]
    return BenchResult(figures=figures, rows=rows, notes=notes)
