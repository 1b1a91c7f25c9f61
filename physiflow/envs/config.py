"""What every G1 task shares: the joint and proprioception sizes and :class:`ControlConfig`."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from physiflow.envs.randomization import DomainRandomization
from physiflow.robot.conventions import NUM_JOINTS

PROPRIO_DIM = 3 + 3 + 3 * NUM_JOINTS
"""One proprioception frame: gyro (3), gravity in the pelvis frame (3), joint pos, joint vel, last action (29 each)."""


@dataclass(frozen=True)
class ControlConfig:
    """Rates, proprioception history, randomisation and fall detection shared by the G1 tasks.

    Raises ``ValueError`` naming the field for a non-positive ``control_dt``, ``timestep`` or ``history``,
    or a ``control_dt`` that is not a whole number of timesteps.
    """

    control_dt: float = 0.02  # policy period (s): 50 Hz
    timestep: float = 0.001  # physics and PD period (s): 1 kHz
    history: int = 5  # proprioception frames stacked in the student observation (newest first)
    randomization: DomainRandomization = field(default_factory=DomainRandomization)
    fall_height: float = 0.3  # pelvis height (m) under which the robot has fallen
    max_speed: float = 100.0  # any |qvel| above this (m/s, rad/s) counts as a physics divergence
    target_margin: float = 0.1  # absolute joint targets may lie this far (rad) outside the joint ranges

    def __post_init__(self):
        for name in ("control_dt", "timestep", "history"):
            value = getattr(self, name)
            if not value > 0:
                raise ValueError(f"{name} must be positive, got {value!r}")
        if not isinstance(self.history, int):
            raise ValueError(f"history must be an integer, got {self.history!r}")
        self.substeps  # noqa: B018  (validates control_dt against timestep)

    @property
    def substeps(self) -> int:
        """Physics steps per control step."""
        steps = self.control_dt / self.timestep
        if abs(steps - round(steps)) > 1e-9 or round(steps) < 1:
            raise ValueError(f"control_dt {self.control_dt} must be a multiple of timestep {self.timestep}")
        return round(steps)


def action_bounds(config: ControlConfig, joint_low: np.ndarray,
                  joint_high: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The range ``(low [29], high [29])`` of a task's actions. Absolute joint targets: the joint ranges widened
    by ``target_margin``; residual ones (a config with ``action_mode="residual"``): the actions that move a target
    at most ``max_residual`` rad from the reference. Actions outside are clipped into it and flagged
    (``action_clipped``)."""
    if getattr(config, "action_mode", "absolute") == "residual":
        bound = np.full(NUM_JOINTS, config.max_residual / config.action_scale)
        return -bound, bound
    return joint_low - config.target_margin, joint_high + config.target_margin
