"""``flow`` benchmark: the paper's Fig. 3 on this machine — latency and smoothness of FM, DDPM and AR.

All generators share the compact Gemma backbone, are trained in the same run on synthesized task motions
(``--train-steps`` each; ``--checkpoint-dir`` keeps them and reuses them in a later run), and are timed with
one thread. ``fm`` is the default flow model (rank-4 data noise prior), ``fm_white`` the paper's (white noise).

Smoothness is measured on autonomous rollouts from held-out motions (``--held-out-seeds`` per task; each
chunk conditioned on the last executed frame, 5 of 10 frames executed), averaged over ``--rollout-seeds``
noise seeds (``*_std``: their spread). ``*_fused`` also fuse the overlapping frames (weight 0.8);
``fm_cool`` samples the default flow model at ``--temperature``; ``ddim`` is the DDPM model with 10 DDIM
steps. Over the 29 joints: ``tv`` = mean |q_{k+1} - q_k| per frame (rad), ``jerk`` = mean |third difference|
x fps^3 (rad/s^3). A lower ``tv`` also means less motion: ``*_tv_vs_ground_truth`` is how much a
generator moves against the held-out motions it started from (1 = as much).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from physiflow.bench import BenchResult, latency_ms, positive_float, positive_int, register
from physiflow.data.motion_chunks import motion_chunk_dataset
from physiflow.losses.flow import AutoregressiveLoss, DDPMLoss, FlowMatchingLoss
from physiflow.modules.flow import MotionAutoregressive, MotionDDPM, MotionFlowMatcher, MotionGeneratorConfig
from physiflow.modules.hierarchy import rollout_chunks
from physiflow.motion import TASKS, synthesize
from physiflow.motion.synth import SynthesisError
from physiflow.trainers.flow import train_generator

FPS = 50.0
EXECUTED = 5  # frames executed per chunk
GENERATORS = {  # label: (model class, loss class, config)
    "fm": (MotionFlowMatcher, FlowMatchingLoss, MotionGeneratorConfig()),
    "fm_white": (MotionFlowMatcher, FlowMatchingLoss, MotionGeneratorConfig().with_white_noise()),
    "ddpm": (MotionDDPM, DDPMLoss, MotionGeneratorConfig()),
    "ar": (MotionAutoregressive, AutoregressiveLoss, MotionGeneratorConfig()),
}


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--train-steps", type=positive_int, default=800, help="training steps per generator")
    parser.add_argument("--seeds", type=positive_int, default=4, help="synthesized motions per task for training")
    parser.add_argument("--repeats", type=positive_int, default=30, help="timed chunks per setting")
    parser.add_argument("--rollout-chunks", type=positive_int, default=16)
    parser.add_argument("--held-out-seeds", type=positive_int, default=4, help="held-out motions per task (smoothness)")
    parser.add_argument("--rollout-seeds", type=positive_int, default=3, help="noise seeds per smoothness rollout")
    parser.add_argument("--temperature", type=positive_float, default=0.5, help="FM sampling temperature of fm_cool")
    parser.add_argument("--checkpoint-dir", type=Path, default=None,
                        help="save the trained generators here; reuse those already there (same steps and seeds)")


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


def _generators(train, args) -> dict:
    """The trained generators by label: loaded from ``--checkpoint-dir`` where saved there, else trained (seeded)."""
    models = {}
    for label, (model_class, loss_class, config) in GENERATORS.items():
        path = None if args.checkpoint_dir is None else (
            args.checkpoint_dir / f"{label}_steps{args.train_steps}_seeds{args.seeds}.safetensors")
        if path is not None and path.exists():
            models[label] = model_class.load(path).eval()
            continue
        torch.manual_seed(0)
        model = model_class(config)
        model.fit_normalizer(train)
        train_generator(loss_class(model), train, steps=args.train_steps, desc=label)
        if path is not None:
            model.save(path)
        models[label] = model.eval()
    return models


def _latency_settings(models: dict) -> dict:
    fm, ddpm = models["fm"], models["ddpm"]
    settings = {f"fm_euler_{n}": (lambda z, s, n=n: fm.sample(z, s, steps=n)) for n in (1, 2, 5, 10)}
    settings.update({f"fm_heun_{n}": (lambda z, s, n=n: fm.sample(z, s, steps=n, method="heun")) for n in (2, 5)})
    settings.update({"fm_white_euler_5": lambda z, s: models["fm_white"].sample(z, s, steps=5),
                     "ddpm_100": lambda z, s: ddpm.sample(z, s),
                     "ddim_10": lambda z, s: ddpm.sample(z, s, sampler="ddim"),
                     "ar_kv_cache": lambda z, s: models["ar"].sample(z, s)})
    return settings


def _latency(settings: dict, train, repeats: int) -> tuple[list[dict], dict[str, float]]:
    rows, figures = [], {}
    for name, fn in settings.items():
        for batch in (1, 8):
            z, s = train["z_vl"][:batch], train["state"][:batch]
            lat = latency_ms(lambda fn=fn, z=z, s=s: fn(z, s), repeats)
            rows.append({"generator": name, "batch": batch, "mean_ms": lat["mean"], "p50_ms": lat["p50"],
                         "p99_ms": lat["p99"], "per_sample_ms": lat["mean"] / batch})
            figures[f"{name}_b{batch}_ms"] = lat["mean"]
            if batch == 1:
                figures[f"{name}_b1_p99_ms"] = lat["p99"]
    return rows, figures


def _held_out_motions(task: str, count: int) -> list:
    """The first ``count`` motions of ``task`` the synthesizer accepts from seed 1000 on (it rejects a few)."""
    motions = []
    for seed in range(1000, 1000 + 4 * count):
        try:
            motions.append(synthesize(task, seed=seed))
        except SynthesisError:
            continue
        if len(motions) == count:
            break
    return motions


def _held_out_starts(train, args):
    """Start states ``[N, 38]``, task latents ``[N, 256]`` and ground-truth joints ``[N, T, 29]`` of the held-out
    motions long enough for the rollout (each starts at most 1 s in: inside the motion, not its idle)."""
    frames = args.rollout_chunks * EXECUTED
    motions = [m for task in TASKS for m in _held_out_motions(task, args.held_out_seeds)]
    motions = [m for m in motions if m.clip.num_frames > frames + 51]
    first = [min(50, m.clip.num_frames - frames - 1) for m in motions]
    start = torch.tensor(np.stack([m.clip.state[f] for m, f in zip(motions, first, strict=True)]), dtype=torch.float32)
    task_rows = [int((train["task_id"] == TASKS.index(m.metadata["task"])).nonzero()[0]) for m in motions]
    truth = np.stack([m.clip.state[f + 1 : f + frames + 1, 9:] for m, f in zip(motions, first, strict=True)])
    return start, train["z_vl"][task_rows], truth


def _smoothness(models: dict, settings: dict, train, args) -> dict[str, float]:
    """Seed-averaged ``tv`` and ``jerk`` (and their spread) of each generator's rollouts, unfused and fused;
    ``settings``: the timed samplers (:func:`_latency_settings`)."""
    start, z, truth = _held_out_starts(train, args)
    generators = {"fm": settings["fm_euler_5"], "fm_white": settings["fm_white_euler_5"],
                  "ddpm": settings["ddpm_100"], "ddim": settings["ddim_10"], "ar": settings["ar_kv_cache"],
                  "fm_cool": lambda z, s: models["fm"].sample(z, s, temperature=args.temperature)}
    figures = {f"ground_truth_{key}": value for key, value in smoothness(truth).items()}
    figures["held_out_rollouts"] = len(start)
    with torch.no_grad():
        for name, fn in generators.items():
            for suffix, fuse in (("", 0.0), ("_fused", 0.8)):
                runs = []
                for seed in range(args.rollout_seeds):
                    torch.manual_seed(seed)
                    runs.append(smoothness(rollout_chunks(fn, start, z, chunks=args.rollout_chunks, fuse=fuse,
                                                          execute=EXECUTED)[..., 9:].numpy()))
                for key in ("tv", "jerk"):
                    figures[f"{name}{suffix}_{key}"] = float(np.mean([run[key] for run in runs]))
                    figures[f"{name}{suffix}_{key}_std"] = float(np.std([run[key] for run in runs]))
    return figures


def _smoothness_rows(figures: dict) -> list[dict]:
    """Ratios against unfused AR (as in the paper) and against the ground truth's motion, as figures and rows."""
    rows = []
    names = [key[: -len("_jerk_std")] for key in figures if key.endswith("_jerk_std")]
    for name in (*names, "ground_truth"):
        for key in ("tv", "jerk"):
            figures[f"{name}_{key}_vs_ar"] = figures[f"{name}_{key}"] / figures[f"ar_{key}"]
        figures[f"{name}_tv_vs_ground_truth"] = figures[f"{name}_tv"] / figures["ground_truth_tv"]
        rows.append({"generator": f"smoothness: {name}", "tv_rad": figures[f"{name}_tv"],
                     "tv_std": figures.get(f"{name}_tv_std", 0.0), "tv_vs_ar": figures[f"{name}_tv_vs_ar"],
                     "moves_vs_truth": figures[f"{name}_tv_vs_ground_truth"], "jerk_rad_s3": figures[f"{name}_jerk"],
                     "jerk_std": figures.get(f"{name}_jerk_std", 0.0), "jerk_vs_ar": figures[f"{name}_jerk_vs_ar"]})
    return rows


def _compute_figures(models: dict, train, repeats: int) -> dict[str, float]:
    fm, z, s = models["fm"], train["z_vl"][:1], train["state"][:1]
    flops = _velocity_flops(fm, z, s)
    forward_ms = latency_ms(lambda: fm.velocity(torch.randn(1, 10, 38), torch.ones(1), z, s), repeats)["mean"]
    return {"fm_forward_gflops_per_s": flops / (forward_ms / 1e3) / 1e9, "fm_forward_mflop": flops / 1e6,
            "matmul_peak_gflops_per_s": _matmul_peak_gflops(), "parameters": sum(p.numel() for p in fm.parameters())}


@register("flow", _add_arguments)
def run(args: argparse.Namespace) -> BenchResult:
    """FM (Euler/Heun) vs DDPM vs AR: chunk latency (B=1, B=8), smoothness, achieved GFLOP/s (1 thread)."""
    torch.set_num_threads(1)
    train = motion_chunk_dataset([synthesize(t, seed=s) for t in TASKS for s in range(args.seeds)], stride=2)
    models = _generators(train, args)
    settings = _latency_settings(models)
    rows, figures = _latency(settings, train, args.repeats)
    figures.update(_compute_figures(models, train, args.repeats))
    figures.update({
        "fm_chunk_ms": figures["fm_euler_5_b1_ms"], "ddpm_chunk_ms": figures["ddpm_100_b1_ms"],
        "ar_chunk_ms": figures["ar_kv_cache_b1_ms"], "fm_per_sample_ms_b8": figures["fm_euler_5_b8_ms"] / 8,
        "fm_vs_ddpm": figures["ddpm_100_b1_ms"] / figures["fm_euler_5_b1_ms"],
        "fm_vs_ar": figures["ar_kv_cache_b1_ms"] / figures["fm_euler_5_b1_ms"],
    })  # fmt: skip
    figures.update(_smoothness(models, settings, train, args))
    rows += _smoothness_rows(figures)
    notes = [f"compact Gemma ({figures['parameters']} parameters), 1 thread; FM = Euler 5 steps, rank-4 data noise "
             "prior (the default); fm_white: the paper's white noise",
             f"smoothness: {figures['held_out_rollouts']} held-out rollouts x {args.rollout_seeds} seeds, "
             f"{args.rollout_chunks} chunks; fm_cool: FM at temperature {args.temperature}; *_fused: overlap "
             "fusion 0.8; moves_vs_truth: tv against the held-out motions' (lower tv can mean moving less)",
             f"FM forward {figures['fm_forward_mflop']:.1f} MFLOP at {figures['fm_forward_gflops_per_s']:.2f} GFLOP/s "
             f"vs matmul peak {figures['matmul_peak_gflops_per_s']:.1f} GFLOP/s"]
    return BenchResult(figures=figures, rows=rows, notes=notes)
