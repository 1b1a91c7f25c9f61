"""``pipeline`` benchmark: closed-loop real-time factor of the whole hierarchy on one scene env.

The policy is the PhysiFlow variant in physics mode: the intent CVAE prior at 10 Hz on ego + exo images
rendered by the scene, the compact flow model (Euler, its configured steps) at 10 Hz, the student tracker
at 50 Hz and the PD servos at 1 kHz. Two intent configs: ``compact`` (tiny SigLIP towers, 64 px) and
``siglip_b16`` (SigLIP ViT-B/16 sizes, 224 px; random weights, the cost does not depend on them). The
``shipped`` is the shipped system itself (``PhysiFlowSystem.load()``), when the checkout has it. The
real-time factor is simulated seconds per wall-clock second of the control loop (policy + env step; >= 1:
faster than real time); episode resets after a fall (motion synthesis, scene layout) are not counted.
"""

from __future__ import annotations

import argparse
import time

import torch
from torchrl.envs.utils import step_mdp

from physiflow.bench import BenchResult, positive_int, register
from physiflow.bench.cvae import TINY, VIT_B16
from physiflow.checkpoints import SHIPPED_STUDENT, SHIPPED_SYSTEM
from physiflow.modules.flow import MotionFlowMatcher, MotionGeneratorConfig
from physiflow.modules.hierarchy import hierarchical_env
from physiflow.modules.intent import IntentCVAE, IntentCVAEConfig
from physiflow.modules.system import PhysiFlowSystem
from physiflow.modules.tracker import MotionTracker


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--steps", type=positive_int, default=250, help="control steps (50 Hz) per configuration")
    parser.add_argument("--task", default="navigation_short")


def _system(intent_config: dict | None) -> PhysiFlowSystem:
    """The shipped system (``None``), or the shipped tracker and a compact flow model under an intent of these
    sizes (random weights)."""
    if intent_config is None:
        return PhysiFlowSystem.load()
    return PhysiFlowSystem(intent=IntentCVAE(IntentCVAEConfig(**intent_config)).eval(),
                           tracker=MotionTracker.load(SHIPPED_STUDENT),
                           flow=MotionFlowMatcher(MotionGeneratorConfig.compact()).eval())


def _realtime_factor(system: PhysiFlowSystem, args: argparse.Namespace) -> tuple[float, dict[str, float]]:
    from physiflow.envs import make_env

    policy = system.policy("physiflow", "physics", profile=True)
    env = hierarchical_env(make_env("scene", scene_task=args.task, from_pixels=True, **system.scene_views,
                                    mode="physics", extra_time=60.0, pd_gains=system.tracker.config.pd_gains), policy)
    td = env.step_and_maybe_reset(policy(env.reset()))[1]  # warm-up (first renders, lazy init)
    policy.timings.clear()
    policy.calls.clear()
    wall, resets = 0.0, 0
    for _ in range(args.steps):
        start = time.perf_counter()
        td = env.step(policy(td))
        wall += time.perf_counter() - start
        td = step_mdp(td)
        if td["done"].any():  # a fall ends the episode: the reset (synthesis, layout) is not control time
            td, resets = env.reset(), resets + 1
    latency = policy.latency_ms()
    per_step_policy = sum(policy.timings.values()) / args.steps
    latency["env_step_incl_render"] = 1e3 * (wall / args.steps - per_step_policy)
    latency["resets"] = resets
    return args.steps * 0.02 / wall, latency


@register("pipeline", _add_arguments)
def run(args: argparse.Namespace) -> BenchResult:
    """Real-time factor of the closed loop (compact and SigLIP-B/16 intents) with a per-brain breakdown."""
    torch.set_num_threads(1)
    figures, rows = {}, []
    configs = {"compact": {**TINY, "latent_dim": 256}, "siglip_b16": {**VIT_B16, "latent_dim": 256}}
    if (SHIPPED_SYSTEM / "system.json").is_file():
        configs["shipped"] = None
    for name, config in configs.items():
        rtf, latency = _realtime_factor(_system(config), args)
        figures[f"realtime_factor_{name}"] = rtf
        rows.append({"config": name, "what": "real-time factor", "value": rtf, "unit": "x"})
        figures[f"episode_resets_{name}"] = latency.pop("resets")
        for brain, ms in latency.items():
            figures[f"{brain}_ms_{name}"] = ms
            rows.append({"config": name, "what": f"{brain} per call", "value": ms, "unit": "ms"})
    notes = [f"1 env, {args.steps} control steps of {args.task!r}, physics at 1 kHz, 1 torch thread; intent and "
             "planner run every 5th step, the controller and the env every step"]
    return BenchResult(figures=figures, rows=rows, notes=notes)
