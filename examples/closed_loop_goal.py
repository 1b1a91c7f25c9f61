"""Where the intent says the goal is when the system drives: its goal head in closed loop, against the truth.

The intent's `goal_probe_r2` is measured on views along the ground-truth motion. This runs the system itself
(kinematic mode: the planner's motion is played back exactly) in the scenes of a navigation task and reads, every
0.5 s, the goal the latent the hierarchy planned with holds (the intent's goal head, ``IntentCVAE.goal_head``; for
a system with a task readout, the goal of its features), in the robot's heading frame, beside the true goal in the
same frame, and how far the robot is from the ground-truth path.

    python examples/closed_loop_goal.py --system DIR --tasks navigation_long navigate_sit --episodes 4 \
        --json outputs/closed_loop_goal.json

Figures per task: ``goal_error_m`` (mean distance between the goal head and the true goal over the episode),
``lateral_error_m`` (its sideways part), ``final_distance_m`` (robot to goal at the end) and, for comparison,
``goal_error_start_m`` (the first second, before the robot has moved off the ground-truth path) and
``goal_error_near_m`` (within 1 m of the goal, where the walk has to stop).
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")  # headless views, set before torchrl loads mujoco

import numpy as np
import torch
from torchrl.envs.utils import step_mdp

from physiflow.envs import make_env
from physiflow.modules.hierarchy import STATE, Z_VL, hierarchical_env
from physiflow.modules.system import PhysiFlowSystem
from physiflow.motion.tasks import ORACLE_GOAL, goal_in_heading_frame, task_goal
from physiflow.robot.conventions import quat_yaw, rot6d_to_quat

EVERY = 25  # control steps between readings (0.5 s at 50 Hz)
NEAR_M = 1.0  # goal_error_near_m: readings this close to the goal


def said_goal(system: PhysiFlowSystem, z: torch.Tensor) -> np.ndarray:
    """The goal ``[B, 2]`` (robot heading frame) that the planning latents ``z [B, D]`` hold."""
    if system.readout is not None:
        return z[:, ORACLE_GOAL].numpy()
    with torch.no_grad():
        return system.intent.goal_head(z).numpy()


def run_task(system: PhysiFlowSystem, task: str, *, episodes: int, seed: int) -> dict:
    """One task's readings and figures (module docstring)."""
    policy = system.policy("physiflow", "kinematic")
    torch.manual_seed(seed)
    env = hierarchical_env(make_env("scene", num_envs=episodes, scene_task=task, mode="kinematic", from_pixels=True,
                                    **system.scene_views, seed=seed), policy)
    td = env.reset()  # (each reset draws the episode's motion and scene)
    goals = [np.asarray(task_goal(task, e.task.motion.metadata)) for e in env.base_env.envs]
    paths = [e.task.motion.clip.root_pos[:, :2] for e in env.base_env.envs]
    readings: list[list[dict]] = [[] for _ in range(episodes)]
    finished, step = torch.zeros(episodes, dtype=torch.bool), 0
    while not finished.all():
        td = env.step(policy(td).set("_step", ~finished.reshape(-1, 1)))
        if step % EVERY == 0:
            robots = td["observation", "state"].reshape(episodes, -1)
            headings = quat_yaw(rot6d_to_quat(robots[:, 3:9])).numpy()
            said = said_goal(system, td["next", STATE, Z_VL].reshape(episodes, -1))
            for i in torch.nonzero(~finished).reshape(-1).tolist():
                xy = robots[i, :2].numpy()
                true = goal_in_heading_frame(goals[i][:2], xy[None], headings[i : i + 1])[0]
                readings[i].append({"t": step / 50, "true": true.tolist(), "said": said[i].tolist(),
                                    "off_path_m": float(np.linalg.norm(paths[i] - xy, axis=1).min()),
                                    "distance_m": float(np.linalg.norm(goals[i][:2] - xy))})
        finished |= td["next", "done"].reshape(-1).cpu()
        td = step_mdp(td)
        step += 1
    env.close()
    return summarize(readings)


def summarize(readings: list[list[dict]]) -> dict:
    def error(r):
        return float(np.linalg.norm(np.subtract(r["said"], r["true"])))

    every = [r for episode in readings for r in episode]
    start = [r for r in every if r["t"] < 1.0]
    near = [r for r in every if r["distance_m"] < NEAR_M]
    return {"goal_error_m": float(np.mean([error(r) for r in every])),
            "lateral_error_m": float(np.mean([abs(r["said"][1] - r["true"][1]) for r in every])),
            "goal_error_start_m": float(np.mean([error(r) for r in start])),
            "goal_error_near_m": float(np.mean([error(r) for r in near])) if near else float("nan"),
            "final_distance_m": float(np.mean([episode[-1]["distance_m"] for episode in readings])),
            "final_off_path_m": float(np.mean([episode[-1]["off_path_m"] for episode in readings])),
            "readings": readings}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--system", type=Path, required=True)
    parser.add_argument("--tasks", nargs="+", default=["navigation_long", "navigation_short", "navigate_sit"])
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, required=True)
    args = parser.parse_args(argv)
    system = PhysiFlowSystem.load(args.system)
    result = {"system": str(args.system), "episodes": args.episodes, "seed": args.seed, "tasks": {}}
    for task in args.tasks:
        result["tasks"][task] = run_task(system, task, episodes=args.episodes, seed=args.seed)
        figures = {k: round(v, 3) for k, v in result["tasks"][task].items() if k != "readings"}
        print(task, figures, flush=True)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
