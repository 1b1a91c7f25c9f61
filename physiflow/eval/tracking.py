"""Closed-loop evaluation of a motion tracker on clips: success, body-position and joint errors."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

from physiflow.envs import NO_RANDOMIZATION, make_dm_env
from physiflow.envs.tracking import METRICS
from physiflow.motion.clip import MotionClip
from physiflow.motion.tasks import TOLERANCES

ANCHOR_TOLERANCE_M = TOLERANCES["position_m"]  # the tasks' own tolerances
HEADING_TOLERANCE_RAD = math.radians(TOLERANCES["angle_deg"])


def run_clip(tracker, clip: MotionClip, *, policy: str = "student", timestep: float = 0.001) -> dict:
    """Track ``clip`` from its first frame in closed loop (no randomisation, no pushes) with the mean action.

    Beside the root-relative figures (``body_pos_error_mm``, ``joint_error_rad``), the global ones that see
    drift: the anchor's (torso's) position error at the clip's end and on average, the heading error at the
    end, and ``anchor_success`` (complete, and ending within the tasks' position and angle tolerances of the
    reference: 0.3 m and 10 degrees)."""
    env = make_dm_env("tracking", motions=[clip], seed=0, randomization=NO_RANDOMIZATION, random_start=False,
                      adaptive_sampling=False, timestep=timestep, **tracker.config.tracking_contract())
    head = tracker.student_head if policy == "student" else tracker.teacher_head
    key = "student" if policy == "student" else "teacher"
    timestep_ = env.reset()
    body, joint, anchor, steps = [], [], [], 0
    with torch.no_grad():
        while True:
            obs = torch.as_tensor(timestep_.observation[key], dtype=torch.float32)
            timestep_ = env.step(head(obs)[0].numpy().astype(np.float64))
            steps += 1
            metrics = dict(zip(METRICS, timestep_.observation["metrics"], strict=True))
            joint.append(metrics["joint_error_rad"])
            body.append(metrics["body_pos_error_m"])
            anchor.append(metrics["anchor_pos_error_m"])
            if timestep_.last():
                break
    complete = timestep_.discount == 1.0 and not env.task.diverged
    end_anchor, end_heading = float(anchor[-1]), float(metrics["heading_error_rad"])
    return {"clip": clip.name, "success": bool(complete), "steps": steps, "clip_steps": len(env.task.reference) - 1,
            "body_pos_error_mm": 1e3 * float(np.mean(body)), "joint_error_rad": float(np.mean(joint)),
            "anchor_pos_error_end_m": end_anchor, "anchor_pos_error_mean_m": float(np.mean(anchor)),
            "heading_error_end_rad": end_heading,
            "anchor_success": bool(complete and end_anchor <= ANCHOR_TOLERANCE_M
                                   and end_heading <= HEADING_TOLERANCE_RAD)}


def evaluate_tracker(tracker, clips: Sequence[MotionClip], *, policy: str = "student",
                     timestep: float = 0.001) -> dict:
    """Rows per clip and a summary: ``success_rate``, ``body_pos_error_mm``, ``joint_error_rad``."""
    rows = [run_clip(tracker, clip, policy=policy, timestep=timestep) for clip in clips]
    summary = {
        "success_rate": float(np.mean([r["success"] for r in rows])),
        "body_pos_error_mm": float(np.mean([r["body_pos_error_mm"] for r in rows])),
        "joint_error_rad": float(np.mean([r["joint_error_rad"] for r in rows])),
        "completed_fraction": float(np.mean([r["steps"] / max(r["clip_steps"], 1) for r in rows])),
        "anchor_success_rate": float(np.mean([r["anchor_success"] for r in rows])),
        "anchor_pos_error_end_m": float(np.mean([r["anchor_pos_error_end_m"] for r in rows])),
        "anchor_pos_error_mean_m": float(np.mean([r["anchor_pos_error_mean_m"] for r in rows])),
        "heading_error_end_rad": float(np.mean([r["heading_error_end_rad"] for r in rows])),
        "clips": len(rows),
    }
    return {"summary": summary, "rows": rows}
