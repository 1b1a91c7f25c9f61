"""``tracker`` benchmark: training frames/s (collection + PPO update) vs env-only rollout, student latency."""

from __future__ import annotations

import argparse
import tempfile

import torch
from tensordict import TensorDict

from physiflow.bench import BenchResult, env_steps_per_s, latency_ms, positive_int, register
from physiflow.envs import DomainRandomization
from physiflow.modules.tracker import MotionTracker
from physiflow.motion import MotionLibrary, synthesize
from physiflow.trainers.tracker import TrackerTrainConfig, TrackerTrainer, frames_per_second


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--envs", type=positive_int, default=TrackerTrainConfig.num_envs)
    parser.add_argument("--steps", type=positive_int, default=TrackerTrainConfig.steps_per_env)
    parser.add_argument("--iterations", type=positive_int, default=6,
                        help="training iterations timed (after one warm-up)")
    parser.add_argument("--latency-steps", type=positive_int, default=500)


def student_step_ms(tracker: MotionTracker, steps: int) -> float:
    """Median latency (ms) of one action of the deployed student (the deterministic actor on a TensorDict)
    from a single observation."""
    td = TensorDict({tracker.student_key: torch.randn(1, tracker.config.student_dim)}, batch_size=[1])
    student = tracker.deterministic_student()
    return latency_ms(lambda: student(td), steps, warmup=0)["p50"]


def _training_fps(library, config: TrackerTrainConfig, iterations: int, *, env_rate: bool = False) -> dict:
    with tempfile.TemporaryDirectory() as out:
        trainer = TrackerTrainer(library, config, out)
        rates = {"env_fps": env_steps_per_s(trainer.env, config.steps_per_env * 2, warmup=4)} if env_rate else {}
        rates["train_fps"] = frames_per_second(trainer, iterations)
    return {**rates, "tracker": trainer.tracker}


@register("tracker", _add_arguments)
def run(args: argparse.Namespace) -> BenchResult:
    """Tracker training frames/s before (the paper's recipe on the full physics) and after (the defaults: the
    peers' recipe on the cheaper training physics), env-only frames/s of the defaults, student latency."""
    torch.set_num_threads(1)
    clips = [synthesize(task, seed=0).clip for task in ("locomotion", "turn_left", "raise_arm")]
    library = MotionLibrary(clips, with_bodies=False)
    sizes = {"num_envs": args.envs, "steps_per_env": args.steps, "randomization": DomainRandomization(),
             "world_every_minutes": 0.0}
    before = _training_fps(library, TrackerTrainConfig.paper(**sizes), args.iterations)
    after = _training_fps(library, TrackerTrainConfig(**sizes), args.iterations, env_rate=True)
    sync = _training_fps(library, TrackerTrainConfig(**sizes, collector="sync"), args.iterations)
    latency = student_step_ms(after["tracker"], args.latency_steps)
    defaults = TrackerTrainConfig(**sizes)
    figures = {"train_fps_before": before["train_fps"], "train_fps": after["train_fps"],
               "train_speedup": after["train_fps"] / before["train_fps"], "env_fps": after["env_fps"],
               "ratio": after["train_fps"] / after["env_fps"], "train_fps_sync": sync["train_fps"],
               "ratio_sync": sync["train_fps"] / after["env_fps"], "training_timestep": defaults.timestep,
               "student_step_ms": latency, "num_envs": args.envs, "frames_per_batch": defaults.frames_per_batch}
    rows = [{"what": "training before: the paper's recipe, full physics (AsyncCollector + PPO)",
             "figure": before["train_fps"], "unit": "frames/s"},
            {"what": f"training now: the defaults ({defaults.phase}, {defaults.pd_gains} gains, contacts "
                     f"{defaults.contacts}, solver {defaults.solver})", "figure": after["train_fps"],
             "unit": "frames/s"},
            {"what": "env-only rollout of the defaults (TorchRL, zero actions)", "figure": after["env_fps"],
             "unit": "frames/s"},
            {"what": "training now, Collector (in-process, on-policy)", "figure": sync["train_fps"],
             "unit": "frames/s"},
            {"what": "student inference, one 50 Hz step", "figure": latency, "unit": "ms"}]
    notes = [f"{args.envs} envs x {args.steps} steps per iteration, {1 / defaults.timestep:.0f} Hz training physics, "
             "domain randomisation on, one run: compare the figures with each other, not across runs",
             "PPO: 5 epochs x 4 minibatches (fewer when the KL early stop fires); AsyncCollector: the envs step in a "
             "second process while the update runs"]
    return BenchResult(figures=figures, rows=rows, notes=notes)
