"""What every G1 task shares: the joint and proprioception sizes and :class:`ControlConfig`."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from physiflow.envs.randomization import DomainRandomization
from physiflow.robot.conventions import NUM_JOINTS
from physiflow.robot.g1 import pd_gain_arrays, servo_scheme, torque_limits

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
    pd_gains: str = "stiff"  # the PD servo scheme (physiflow.robot.SERVO_SCHEMES): "stiff" or "armature"

    def __post_init__(self):
        for name in ("control_dt", "timestep", "history"):
            value = getattr(self, name)
            if not value > 0:
                raise ValueError(f"{name} must be positive, got {value!r}")
        if not isinstance(self.history, int):
            raise ValueError(f"history must be an integer, got {self.history!r}")
        self.substeps  # noqa: B018  (validates control_dt against timestep)
        servo_scheme(self.pd_gains)  # an unknown scheme is named with the known ones

    @property
    def substeps(self) -> int:
        """Physics steps per control step."""
        steps = self.control_dt / self.timestep
        if abs(steps - round(steps)) > 1e-9 or round(steps) < 1:
            raise ValueError(f"control_dt {self.control_dt} must be a multiple of timestep {self.timestep}")
        return round(steps)


ACTION_SCALINGS = ("uniform", "torque")
"""How residual actions are scaled per joint (see :func:`joint_action_scale`)."""


def joint_action_scale(*, action_scaling: str, action_scale: float, pd_gains: str) -> np.ndarray:
    """The residual per unit of action ``[29]`` (rad), in joint order: ``"uniform"``: ``action_scale`` for every
    joint; ``"torque"``: ``torque limit / kp`` of each joint's servo in the ``pd_gains`` scheme, the residual that
    asks for the joint's full torque (actions then lie in [-1, 1], dm_control's convention; BeyondMimic's unit,
    0.25 torque limit / kp, is an action of 0.25). An unknown scaling raises a ``ValueError`` naming the known."""
    if action_scaling == "uniform":
        return np.full(NUM_JOINTS, float(action_scale))
    if action_scaling == "torque":
        return torque_limits() / pd_gain_arrays(servo_scheme(pd_gains).gains)[0]
    raise ValueError(f"unknown action_scaling {action_scaling!r}; known: {list(ACTION_SCALINGS)}")


def action_bounds(config: ControlConfig, joint_low: np.ndarray,
                  joint_high: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The range ``(low [29], high [29])`` of a task's actions. Absolute joint targets: the joint ranges widened
    by ``target_margin``; residual ones (a config with ``action_mode="residual"``): [-1, 1] with
    ``action_scaling="torque"``, else the actions that move a target at most ``max_residual`` rad from the
    reference. Actions outside are clipped into it and flagged
    (``action_clipped``)."""
    if getattr(config, "action_mode", "absolute") == "residual":
        limit = 1.0 if config.action_scaling == "torque" else config.max_residual / config.action_scale
        bound = np.full(NUM_JOINTS, limit)
        return -bound, bound
    return joint_low - config.target_margin, joint_high + config.target_margin
