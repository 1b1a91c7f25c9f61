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


@register("tracker", _add_arguments)
def run(args: argparse.Namespace) -> BenchResult:
    """Tracker training frames/s vs env-only frames/s (same run) and student inference latency."""
    torch.set_num_threads(1)
    clips = [synthesize(task, seed=0).clip for task in ("locomotion", "turn_left", "raise_arm")]
    library = MotionLibrary(clips, with_bodies=False)
    fps = {}
    default_timestep = TrackerTrainConfig().timestep
    for name, collector, timestep in (("async", "async", default_timestep), ("sync", "sync", default_timestep),
                                      ("500hz", "async", 0.002)):
        config = TrackerTrainConfig(num_envs=args.envs, steps_per_env=args.steps, randomization=DomainRandomization(),
                                    collector=collector, timestep=timestep)
        with tempfile.TemporaryDirectory() as out:
            trainer = TrackerTrainer(library, config, out)
            if name == "async":
                env_fps = env_steps_per_s(trainer.env, args.steps * 2, warmup=4)
            fps[name] = frames_per_second(trainer, args.iterations)
    latency = student_step_ms(trainer.tracker, args.latency_steps)
    figures = {"train_fps": fps["async"], "env_fps": env_fps, "ratio": fps["async"] / env_fps,
               "train_fps_sync": fps["sync"], "ratio_sync": fps["sync"] / env_fps,
               "train_fps_200hz": fps["async"], "train_fps_500hz": fps["500hz"], "training_timestep": default_timestep,
               "student_step_ms": latency, "num_envs": args.envs, "frames_per_batch": config.frames_per_batch}
    rows = [{"what": "env-only rollout (TorchRL, zero actions)", "figure": env_fps, "unit": "frames/s"},
            {"what": "training (default): AsyncCollector + PPO", "figure": fps["async"], "unit": "frames/s"},
            {"what": "training: Collector (in-process, on-policy) + PPO", "figure": fps["sync"], "unit": "frames/s"},
            {"what": "training (default collector) at 500 Hz physics", "figure": fps["500hz"], "unit": "frames/s"},
            {"what": "student inference, one 50 Hz step", "figure": latency, "unit": "ms"}]
    notes = [f"{args.envs} envs x {args.steps} steps per iteration, {1 / default_timestep:.0f} Hz training physics "
             "(and 500 Hz for train_fps_500hz), domain randomisation on",
             "PPO: 5 epochs x 4 minibatches (fewer when the KL early stop fires); AsyncCollector: the envs step in a "
             "second process while the update runs"]
    return BenchResult(figures=figures, rows=rows, notes=notes)
