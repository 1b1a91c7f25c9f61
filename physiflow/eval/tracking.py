"""Closed-loop evaluation of a motion tracker on clips: success, body-position and joint errors."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from physiflow.envs import NO_RANDOMIZATION, make_dm_env
from physiflow.motion.clip import MotionClip


def run_clip(tracker, clip: MotionClip, *, policy: str = "student", timestep: float = 0.001) -> dict:
    """Track ``clip`` from its first frame in closed loop (no randomisation, no pushes) with the mean action."""
    env = make_dm_env("tracking", motions=[clip], seed=0, randomization=NO_RANDOMIZATION, random_start=False,
                      adaptive_sampling=False, timestep=timestep, **tracker.config.tracking_contract())
    head = tracker.student_head if policy == "student" else tracker.teacher_head
    key = "student" if policy == "student" else "teacher"
    timestep_ = env.reset()
    body, joint, steps = [], [], 0
    with torch.no_grad():
        while True:
            obs = torch.as_tensor(timestep_.observation[key], dtype=torch.float32)
            timestep_ = env.step(head(obs)[0].numpy().astype(np.float64))
            steps += 1
            joint.append(timestep_.observation["metrics"][0])
            body.append(timestep_.observation["metrics"][1])
            if timestep_.last():
                break
    complete = timestep_.discount == 1.0 and not env.task.diverged
    return {"clip": clip.name, "success": bool(complete), "steps": steps, "clip_steps": len(env.task.reference) - 1,
            "body_pos_error_mm": 1e3 * float(np.mean(body)), "joint_error_rad": float(np.mean(joint))}


def evaluate_tracker(tracker, clips: Sequence[MotionClip], *, policy: str = "student",
                     timestep: float = 0.001) -> dict:
    """Rows per clip and a summary: ``success_rate``, ``body_pos_error_mm``, ``joint_error_rad``."""
    rows = [run_clip(tracker, clip, policy=policy, timestep=timestep) for clip in clips]
    summary = {
        "success_rate": float(np.mean([r["success"] for r in rows])),
        "body_pos_error_mm": float(np.mean([r["body_pos_error_mm"] for r in rows])),
        "joint_error_rad": float(np.mean([r["joint_error_rad"] for r in rows])),
        "completed_fraction": float(np.mean([r["steps"] / max(r["clip_steps"], 1) for r in rows])),
        "clips": len(rows),
    }
    return {"summary": summary, "rows": rows}
