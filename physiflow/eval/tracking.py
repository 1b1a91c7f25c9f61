"""Closed-loop evaluation of a motion tracker on clips: success, body-position, joint and global anchor errors."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from physiflow.envs import NO_RANDOMIZATION, make_env
from physiflow.motion.clip import MotionClip
from physiflow.motion.library import MotionLibrary
from physiflow.motion.tasks import TOLERANCES

ANCHOR_TOLERANCE_M = TOLERANCES["position_m"]  # the tasks' own tolerances
HEADING_TOLERANCE_RAD = math.radians(TOLERANCES["angle_deg"])


def run_clips(tracker, clips: Sequence[MotionClip], *, policy: str = "student", timestep: float = 0.001,
              contacts: str = "full", solver: str = "exact") -> list[dict]:
    """Track each clip from its first frame in closed loop (no randomisation, no pushes) with the policy's mean
    action (torchrl's deterministic interaction), all clips at once in one :class:`~physiflow.envs.TrackingEnv`
    (one env per clip; an env whose clip is over stops stepping). One row per clip.

    Beside the root-relative figures (``body_pos_error_mm``, ``joint_error_rad``), the global ones that see
    drift: the anchor's (torso's) position error at the clip's end and on average, the heading error at the
    end, and ``anchor_success`` (complete, and ending within the tasks' position and angle tolerances of the
    reference: 0.3 m and 10 degrees)."""
    n = len(clips)
    env = make_env("tracking", num_envs=n, motions=MotionLibrary(list(clips), with_bodies=False), seed=0,
                   randomization=NO_RANDOMIZATION, random_start=False, adaptive_sampling=False, timestep=timestep,
                   contacts=contacts, solver=solver, **tracker.config.tracking_contract())
    actor = tracker.student_actor if policy == "student" else tracker.teacher_actor
    finished, success = torch.zeros(n, dtype=torch.bool), torch.zeros(n, dtype=torch.bool)
    steps = torch.zeros(n, dtype=torch.long)
    sums = {k: torch.zeros(n, dtype=torch.float64)
            for k in ("joint_error_rad", "body_pos_error_m", "anchor_pos_error_m")}
    last: dict[str, torch.Tensor] = {}
    td = env.reset(TensorDict({"clip_id": torch.arange(n)[:, None]}, batch_size=[n]))
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        while not finished.all():
            td = env.step(actor(td).set("_step", ~finished[:, None]))
            nxt, active = td["next"], ~finished
            steps[active] += 1
            for key in sums:
                sums[key][active] += nxt["metrics", key].reshape(-1).double()[active]
            last = {k: torch.where(active, nxt["metrics", k].reshape(-1), last.get(k, torch.zeros(n)))
                    for k in ("anchor_pos_error_m", "heading_error_rad")}
            done = nxt["done"].reshape(-1) & active
            success |= done & nxt["truncated"].reshape(-1) & ~nxt["diverged"].reshape(-1)
            finished |= done
            td = step_mdp(td)
    env.close()
    clip_steps = (env.tracking.table.length - 1).tolist()
    rows = []
    for i, clip in enumerate(clips):
        mean = {k: float(v[i] / steps[i]) for k, v in sums.items()}
        end_anchor, end_heading = float(last["anchor_pos_error_m"][i]), float(last["heading_error_rad"][i])
        rows.append({"clip": clip.name, "success": bool(success[i]), "steps": int(steps[i]),
                     "clip_steps": int(clip_steps[i]), "body_pos_error_mm": 1e3 * mean["body_pos_error_m"],
                     "joint_error_rad": mean["joint_error_rad"], "anchor_pos_error_end_m": end_anchor,
                     "anchor_pos_error_mean_m": mean["anchor_pos_error_m"], "heading_error_end_rad": end_heading,
                     "anchor_success": bool(success[i] and end_anchor <= ANCHOR_TOLERANCE_M
                                            and end_heading <= HEADING_TOLERANCE_RAD)})  # fmt: skip
    return rows


def evaluate_tracker(tracker, clips: Sequence[MotionClip], *, policy: str = "student", timestep: float = 0.001,
                     contacts: str = "full", solver: str = "exact") -> dict:
    """Rows per clip (:func:`run_clips`) and a summary: ``success_rate``, ``body_pos_error_mm``,
    ``joint_error_rad``, ``completed_fraction``, ``anchor_success_rate`` and the mean anchor and heading errors.
    ``contacts`` and ``solver``: the physics presets (:mod:`physiflow.envs.contacts`; the full model by default)."""
    rows = run_clips(tracker, clips, policy=policy, timestep=timestep, contacts=contacts, solver=solver)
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
