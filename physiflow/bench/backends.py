"""``backends`` benchmark: the tracking env on C MuJoCo and on MuJoCo Warp, step for step and in speed.

Both backends start ``--envs`` envs from the same states (each env a synthesized clip from its first frame,
or with ``--random-start`` at the same random phase; no randomisation); the shipped student acts on the C
MuJoCo env for ``--steps`` control steps and the same actions are replayed on the Warp env. Figures: the
largest difference of the student observation (``warp_obs_max_abs_diff``) and of the reward
(``warp_reward_max_abs_diff``) over those steps, whether the terminations agree (``same_terminations``), and
the env steps per second of each backend (zero actions, ``--rate-envs`` envs, ``--rate-steps`` steps) with
the device. Needs the ``warp`` extra.
"""

from __future__ import annotations

import argparse

import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from physiflow.bench import BenchResult, env_steps_per_s, positive_int, register
from physiflow.checkpoints import SHIPPED_STUDENT
from physiflow.envs import NO_RANDOMIZATION, make_env
from physiflow.modules.tracker import MotionTracker
from physiflow.motion import TASKS, MotionLibrary, synthesize


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--envs", type=positive_int, default=4, help="envs compared step for step")
    parser.add_argument("--steps", type=positive_int, default=25, help="control steps compared")
    parser.add_argument("--rate-envs", type=positive_int, nargs="+", default=[4], help="batch sizes timed")
    parser.add_argument("--rate-steps", type=positive_int, default=50, help="control steps per timing")
    parser.add_argument("--device", default="cpu", help="the Warp env's device (cpu or cuda)")
    parser.add_argument("--random-start", action="store_true",
                        help="start each compared env at a random phase of its clip instead of its first frame")


def _envs(backend: str, num_envs: int, tracker: MotionTracker, device: str, *, random_start: bool = False):
    clips = [synthesize(TASKS[i % len(TASKS)], seed=i).clip for i in range(num_envs)]
    return make_env("tracking", num_envs=num_envs, backend=backend, device=device, randomization=NO_RANDOMIZATION,
                    motions=MotionLibrary(clips, with_bodies=False), random_start=random_start,
                    adaptive_sampling=False, **tracker.config.tracking_contract())


def _compare(tracker: MotionTracker, args) -> dict[str, float]:
    """Step both backends with the student's actions on the C env; the largest differences."""
    c_env = _envs("mujoco", args.envs, tracker, "cpu", random_start=args.random_start)
    w_env = _envs("warp", args.envs, tracker, args.device, random_start=args.random_start)
    if args.random_start:  # the same seeds draw the same clips and phases on both
        c_td, w_td = c_env.reset(), w_env.reset()
    else:
        start = TensorDict({"clip_id": torch.arange(args.envs)[:, None]}, batch_size=[args.envs])
        c_td, w_td = c_env.reset(start.clone()), w_env.reset(start.clone().to(args.device))
    actor = tracker.deterministic_student()
    obs_diff = [float((c_td["observation", "student"] - w_td["observation", "student"].cpu()).abs().max())]
    reward_diff, same_done = [], True
    alive = torch.ones(args.envs, dtype=torch.bool)  # envs whose episode has not ended on the C backend
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(args.steps):
            action = actor(c_td.select(*actor.in_keys).clone())["action"]
            c_td = c_env.step(c_td.set("action", action))
            w_td = w_env.step(w_td.set("action", action.to(args.device)))
            c_next, w_next = c_td["next"], w_td["next"].cpu()
            obs_diff.append(float((c_next["observation", "student"] - w_next["observation", "student"])[alive]
                                  .abs().max()))
            reward_diff.append(float((c_next["reward"] - w_next["reward"])[alive].abs().max()))
            same_done &= bool((c_next["done"] == w_next["done"])[alive].all())
            alive &= ~c_next["done"].reshape(-1)
            if not alive.any():
                break
            c_td, w_td = step_mdp(c_td), step_mdp(w_td)
    c_env.close()
    w_env.close()
    return {"warp_obs_max_abs_diff": max(obs_diff), "warp_reward_max_abs_diff": max(reward_diff),
            "same_terminations": same_done}


@register("backends", _add_arguments)
def run(args: argparse.Namespace) -> BenchResult:
    """The tracking env on C MuJoCo and MuJoCo Warp: step-for-step differences and env steps per second."""
    torch.set_num_threads(1)
    tracker = MotionTracker.load(SHIPPED_STUDENT)
    figures: dict = {"device": args.device, "envs": args.envs, "steps": args.steps,
                     "random_start": args.random_start, **_compare(tracker, args)}
    rows = []
    for n in args.rate_envs:
        rates = {}
        for backend, device in (("mujoco", "cpu"), ("warp", args.device)):
            env = _envs(backend, n, tracker, device)
            rates[backend] = env_steps_per_s(env, args.rate_steps, warmup=5)
            env.close()
        figures[f"mujoco_env_steps_per_s[{n}]"] = rates["mujoco"]
        figures[f"warp_env_steps_per_s[{n}]"] = rates["warp"]
        rows.append({"envs": n, "mujoco_env_steps_per_s": rates["mujoco"], "warp_env_steps_per_s": rates["warp"],
                     "warp_over_mujoco": rates["warp"] / rates["mujoco"]})
    first = args.rate_envs[0]
    figures["mujoco_env_steps_per_s"] = figures[f"mujoco_env_steps_per_s[{first}]"]
    figures["warp_env_steps_per_s"] = figures[f"warp_env_steps_per_s[{first}]"]
    notes = [f"Warp on {args.device} against C MuJoCo on this CPU ({torch.get_num_threads()} torch thread; the C "
             "backend steps its envs on one worker thread per core); differences over the envs still running, "
             f"{args.envs} envs x {args.steps} control steps of the shipped student's actions"]
    return BenchResult(figures=figures, rows=rows, notes=notes)
