"""Physical-plausibility checks for motions (synthesized or loaded).

:func:`check_motion` measures joint-limit violations, ground penetration of the soles, sliding of
stance feet, joint jerk and, given a task's metadata, whether the motion achieves its own task.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from physiflow.motion.clip import MotionClip
from physiflow.motion.kinematics import shared_model
from physiflow.motion.tasks import evaluate_task


@dataclass(frozen=True)
class QualityLimits:
    """Pass thresholds of :func:`check_motion`."""

    joint_limit_rad: float = 1e-6  # allowed excursion beyond a joint range
    penetration_m: float = 0.01  # sole corners at most this far below the floor
    stance_slide_m: float = 0.02  # displacement of a foot during one stance phase
    stance_height_m: float = 0.005  # a foot is in stance when its lowest sole corner is below this
    jerk_p99: float = 2500.0  # 99th percentile of |joint jerk| (rad/s^3); real mocap clips: 2500-7600
    jerk_max: float = 30000.0  # largest |joint jerk| (rad/s^3)


@dataclass
class QualityReport:
    """Measured figures of one motion and which limits it fails (empty ``failures`` = passed)."""

    joint_limit_excess_rad: float
    max_penetration_m: float
    max_stance_slide_m: float
    jerk_p99: float
    jerk_max: float
    task: dict[str, Any] = field(default_factory=dict)
    failures: list[str] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return not self.failures


def stance_slides(clip: MotionClip, *, stance_height: float = 0.005) -> np.ndarray:
    """Largest horizontal foot displacement within each stance phase, for both feet: ``[n_phases]``."""
    soles = clip.sole_points  # [T, 2, 4, 3]
    low = soles[..., 2].min(axis=2)  # [T, 2]
    centre = soles[..., :2].mean(axis=2)  # [T, 2, 2]
    slides = []
    for foot in range(2):
        stance = low[:, foot] < stance_height
        edges = np.flatnonzero(np.diff(np.concatenate([[0], stance.astype(int), [0]])))
        for start, stop in zip(edges[::2], edges[1::2], strict=True):
            track = centre[start:stop, foot]
            slides.append(np.linalg.norm(track - track[0], axis=1).max())
    return np.array(slides)


def joint_jerk(clip: MotionClip) -> np.ndarray:
    """``|d^3 q / dt^3|`` by third differences, ``[T - 3, 29]`` (rad/s^3)."""
    if clip.num_frames < 4:
        return np.zeros((0, clip.joint_pos.shape[1]))
    return np.abs(np.diff(clip.joint_pos, 3, axis=0)) * clip.fps**3


def check_motion(
    clip: MotionClip, metadata: Mapping[str, Any] | None = None, *, limits: QualityLimits | None = None
) -> QualityReport:
    """Measure ``clip`` against ``limits``; with task ``metadata`` also check the task is achieved."""
    limits = limits or QualityLimits()
    ranges = shared_model().jnt_range[1:]
    excess = float(np.maximum(clip.joint_pos - ranges[:, 1], ranges[:, 0] - clip.joint_pos).max())
    penetration = float(max(0.0, -clip.sole_points[..., 2].min()))
    slides = stance_slides(clip, stance_height=limits.stance_height_m)
    jerk = joint_jerk(clip)
    report = QualityReport(
        joint_limit_excess_rad=excess,
        max_penetration_m=penetration,
        max_stance_slide_m=float(slides.max()) if len(slides) else 0.0,
        jerk_p99=float(np.percentile(jerk, 99)) if jerk.size else 0.0,
        jerk_max=float(jerk.max()) if jerk.size else 0.0,
    )
    checks = [
        ("joint limits", report.joint_limit_excess_rad, limits.joint_limit_rad),
        ("ground penetration", report.max_penetration_m, limits.penetration_m),
        ("stance-foot sliding", report.max_stance_slide_m, limits.stance_slide_m),
        ("jerk p99", report.jerk_p99, limits.jerk_p99),
        ("jerk max", report.jerk_max, limits.jerk_max),
    ]
    report.failures = [f"{name}: {value:.4g} > {bound:.4g}" for name, value, bound in checks if value > bound]
    if metadata is not None:
        report.task = evaluate_task(metadata["task"], clip, metadata)
        if not report.task["success"]:
            report.failures.append(f"task {metadata['task']} not achieved: {report.task}")
    return report
