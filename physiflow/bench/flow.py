"""``flow`` benchmark: the paper's Fig. 3 on this machine — latency and smoothness of FM, DDPM and AR.

All three generators share the compact Gemma backbone, are trained in the same run on synthesized task
motions (``--train-steps`` each), and are timed with one thread. Smoothness is measured on autonomous
rollouts from held-out motions (each chunk conditioned on the last executed frame, 5 of 10 frames
executed; ``*_fused`` also fuse the overlapping frames, weight 0.8; ``fm_cool`` samples at a lower noise
temperature, ``--temperature``; ``fm_rank4`` is flow matching with the rank-4 data noise prior,
``noise_prior="data", noise_prior_rank=4``): ``tv`` = mean |q_{k+1} - q_k|
per frame (rad), ``jerk`` = mean |third difference| x fps^3 (rad/s^3), over the 29 joints.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from physiflow.bench import BenchResult, register
from physiflow.collectors.motion_chunks import motion_chunk_dataset
from physiflow.losses.flow import AutoregressiveLoss, DDPMLoss, FlowMatchingLoss
from physiflow.modules.chunking import rollout_chunks
from physiflow.modules.flow import MotionAutoregressive, MotionDDPM, MotionFlowMatcher, MotionGeneratorConfig
from physiflow.motion import TASKS, synthesize
from physiflow.trainers.generator import fit_normalizer, train_generator

FPS = 50.0


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--train-steps", type=int, default=800, help="training steps per generator")
    parser.add_argument("--seeds", type=int, default=4, help="synthesized motions per task for training")
    parser.add_argument("--repeats", type=int, default=30, help="timed chunks per setting")
    parser.add_argument("--rollout-chunks", type=int, default=16)
    parser.add_argument("--temperature", type=float, default=0.5, help="FM sampling temperature of fm_cool")


def _latency_ms(fn, repeats: int) -> dict[str, float]:
    with torch.no_grad():
        for _ in range(3):
            fn()
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            fn()
            times.append(1e3 * (time.perf_counter() - start))
    return {"mean": float(np.mean(times)), "p50": float(np.median(times)), "p99": float(np.percentile(times, 99))}


def smoothness(joints: np.ndarray) -> dict[str, float]:
    """``tv`` (rad per frame) and ``jerk`` (rad/s^3) of joint trajectories ``[B, T, 29]``."""
    tv = float(np.abs(np.diff(joints, axis=1)).mean())
    jerk = float(np.abs(np.diff(joints, 3, axis=1)).mean() * FPS**3)
    return {"tv": tv, "jerk": jerk}


def _matmul_peak_gflops(size: int = 1024, repeats: int = 10) -> float:
    a, b = torch.randn(size, size), torch.randn(size, size)
    a @ b
    start = time.perf_counter()
    for _ in range(repeats):
        a @ b
    return 2 * size**3 * repeats / (time.perf_counter() - start) / 1e9


def _velocity_flops(flow: MotionFlowMatcher, z, state) -> int:
    x = torch.randn(z.shape[0], flow.config.horizon, flow.config.state_dim)
    t = torch.ones(z.shape[0])
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        flow.velocity(x, t, z, state)
    return counter.get_total_flops()


def _generators(train, steps: int):
    torch.manual_seed(0)
    fm, ddpm, ar = MotionFlowMatcher(), MotionDDPM(), MotionAutoregressive()
    fm_rank4 = MotionFlowMatcher(MotionGeneratorConfig(noise_prior="data", noise_prior_rank=4))
    for model, loss, desc in ((fm, FlowMatchingLoss(fm), "fm"), (fm_rank4, FlowMatchingLoss(fm_rank4), "fm_rank4"),
                              (ddpm, DDPMLoss(ddpm), "ddpm"), (ar, AutoregressiveLoss(ar), "ar")):
        fit_normalizer(model, train)
        train_generator(loss, train, steps=steps, desc=desc)
        model.eval()
    return fm, fm_rank4, ddpm, ar


@register("flow", _add_arguments)
def run(args: argparse.Namespace) -> BenchResult:
    """FM (Euler/Heun) vs DDPM vs AR: chunk latency (B=1, B=8), smoothness, achieved GFLOP/s (1 thread)."""
    torch.set_num_threads(1)
    train = motion_chunk_dataset([synthesize(t, seed=s) for t in TASKS for s in range(args.seeds)], stride=2)
    held_out = [synthesize(t, seed=1000) for t in TASKS]
    fm, fm_rank4, ddpm, ar = _generators(train, args.train_steps)
    settings = {f"fm_euler_{n}": (lambda z, s, n=n: fm.sample(z, s, steps=n)) for n in (1, 2, 5, 10)}
    settings.update({f"fm_heun_{n}": (lambda z, s, n=n: fm.sample(z, s, steps=n, method="heun")) for n in (2, 5)})
    settings.update({"ddpm_100": lambda z, s: ddpm.sample(z, s),
                     "ddim_10": lambda z, s: ddpm.sample(z, s, sampler="ddim"),
                     "ar_kv_cache": lambda z, s: ar.sample(z, s)})
    rows, figures = [], {}
    for name, fn in settings.items():
        for batch in (1, 8):
            z, s = train["z_vl"][:batch], train["state"][:batch]
            lat = _latency_ms(lambda fn=fn, z=z, s=s: fn(z, s), args.repeats)
            rows.append({"generator": name, "batch": batch, "mean_ms": lat["mean"], "p50_ms": lat["p50"],
                         "p99_ms": lat["p99"], "per_sample_ms": lat["mean"] / batch})
            figures[f"{name}_b{batch}_ms"] = lat["mean"]
    frames = args.rollout_chunks * 5
    held_out = [m for m in held_out if m.clip.num_frames > frames + 51]
    first = [min(50, m.clip.num_frames - frames - 1) for m in held_out]  # start inside the motion, not the idle
    start = torch.tensor(np.stack([m.clip.state[f] for m, f in zip(held_out, first, strict=True)]), dtype=torch.float32)
    z = train["z_vl"][[int((train["task_id"] == TASKS.index(m.metadata["task"])).nonzero()[0]) for m in held_out]]
    generators = {"fm": settings["fm_euler_5"], "ddpm": settings["ddpm_100"], "ar": settings["ar_kv_cache"],
                  "fm_cool": lambda z, s: fm.sample(z, s, steps=5, temperature=args.temperature),
                  "fm_rank4": lambda z, s: fm_rank4.sample(z, s, steps=5)}
    with torch.no_grad():
        for name, fn in generators.items():
            for suffix, fuse in (("", 0.0), ("_fused", 0.8)):
                torch.manual_seed(0)
                joints = rollout_chunks(fn, start, z, chunks=args.rollout_chunks, fuse=fuse)[..., 9:].numpy()
                for key, value in smoothness(joints).items():
                    figures[f"{name}{suffix}_{key}"] = value
    ground_truth = np.stack([m.clip.state[f + 1 : f + frames + 1, 9:] for m, f in zip(held_out, first, strict=True)])
    for key, value in smoothness(ground_truth).items():
        figures[f"ground_truth_{key}"] = value
    flops = _velocity_flops(fm, train["z_vl"][:1], train["state"][:1])
    forward_ms = _latency_ms(lambda: fm.velocity(torch.randn(1, 10, 38), torch.ones(1), train["z_vl"][:1],
                                                 train["state"][:1]), args.repeats)["mean"]
    figures.update({
        "fm_chunk_ms": figures["fm_euler_5_b1_ms"], "ddpm_chunk_ms": figures["ddpm_100_b1_ms"],
        "ar_chunk_ms": figures["ar_kv_cache_b1_ms"], "fm_per_sample_ms_b8": figures["fm_euler_5_b8_ms"] / 8,
        "fm_vs_ddpm": figures["ddpm_100_b1_ms"] / figures["fm_euler_5_b1_ms"],
        "fm_vs_ar": figures["ar_kv_cache_b1_ms"] / figures["fm_euler_5_b1_ms"],
        "fm_forward_gflops_per_s": flops / (forward_ms / 1e3) / 1e9, "fm_forward_mflop": flops / 1e6,
        "matmul_peak_gflops_per_s": _matmul_peak_gflops(),
        "parameters": sum(p.numel() for p in fm.parameters()),
    })  # fmt: skip
    compared = ("fm", "fm_fused", "fm_cool", "fm_cool_fused", "fm_rank4", "fm_rank4_fused", "ddpm", "ddpm_fused")
    for name in compared:  # against unfused AR, as in the paper
        for key in ("tv", "jerk"):
            figures[f"{name}_{key}_vs_ar"] = figures[f"{name}_{key}"] / figures[f"ar_{key}"]
    for name in (*compared, "ar", "ar_fused", "ground_truth"):
        rows.append({"generator": f"smoothness: {name}", "tv_rad": figures[f"{name}_tv"],
                     "jerk_rad_s3": figures[f"{name}_jerk"]})
    notes = [f"compact Gemma ({figures['parameters']} parameters), 1 thread; FM default = Euler 5 steps",
             f"fm_cool: FM at sampling temperature {args.temperature}; fm_rank4: FM with noise_prior='data', rank 4; "
             "*_fused: overlap fusion 0.8; rollouts seeded",
             f"FM forward {figures['fm_forward_mflop']:.1f} MFLOP at {figures['fm_forward_gflops_per_s']:.2f} GFLOP/s "
             f"vs matmul peak {figures['matmul_peak_gflops_per_s']:.1f} GFLOP/s"]
    return BenchResult(figures=figures, rows=rows, notes=notes)
