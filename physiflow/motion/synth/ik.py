"""Numerical leg inverse kinematics on the built-in G1 (damped least squares through MuJoCo Jacobians)."""

from __future__ import annotations

import mujoco
import numpy as np

from physiflow.motion.kinematics import shared_model
from physiflow.robot.g1 import G1_JOINT_NAMES

LEG_SIDES = ("left", "right")
FOOT_BODY = "{side}_ankle_roll_link"


class LegIK:
    """Solve the six joints of each leg so that the foot (ankle-roll link) frame reaches a target pose.

    The pelvis pose and the other joints are inputs; joint limits are enforced by projection at every
    iteration, so a solution never leaves the joint ranges (an unreachable target leaves a residual,
    which :meth:`solve` returns).
    """

    def __init__(self, *, damping: float = 1e-3, iterations: int = 30, tolerance: float = 1e-6):
        self.model = shared_model()
        self.data = mujoco.MjData(self.model)
        self.damping, self.iterations, self.tolerance = damping, iterations, tolerance
        self.joint_index = {
            side: np.array([G1_JOINT_NAMES.index(j) for j in G1_JOINT_NAMES if j.startswith(f"{side}_")][:6])
            for side in LEG_SIDES
        }
        self.dof_index = {side: 6 + idx for side, idx in self.joint_index.items()}
        self.body_id = {side: self.model.body(FOOT_BODY.format(side=side)).id for side in LEG_SIDES}
        ranges = self.model.jnt_range[1:]
        self.lower, self.upper = ranges[:, 0], ranges[:, 1]
        self._jacp = np.zeros((3, self.model.nv))
        self._jacr = np.zeros((3, self.model.nv))

    def _errors(self, side: str, pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
        body = self.body_id[side]
        err_rot = np.zeros(3)
        diff = np.zeros(4)
        conj = np.zeros(4)
        mujoco.mju_negQuat(conj, self.data.xquat[body])
        mujoco.mju_mulQuat(diff, quat, conj)
        mujoco.mju_quat2Vel(err_rot, diff, 1.0)
        return np.concatenate([pos - self.data.xpos[body], err_rot])

    def solve(self, qpos: np.ndarray, targets: dict[str, tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, float]:
        """Leg joints of ``qpos [36]`` (root and other joints kept) reaching ``targets[side] = (pos, wxyz)``.

        Returns the solved ``qpos`` and the largest residual (position m + rotation rad) over the legs.
        """
        q = np.array(qpos, dtype=np.float64)
        data = self.data
        residual = np.inf
        for _ in range(self.iterations):
            data.qpos[:] = q
            mujoco.mj_kinematics(self.model, data)
            mujoco.mj_comPos(self.model, data)
            residual = 0.0
            for side, (pos, quat) in targets.items():
                err = self._errors(side, pos, quat)
                residual = max(residual, float(np.abs(err).max()))
                mujoco.mj_jacBody(self.model, data, self._jacp, self._jacr, self.body_id[side])
                jac = np.vstack([self._jacp, self._jacr])[:, self.dof_index[side]]
                step = jac.T @ np.linalg.solve(jac @ jac.T + self.damping * np.eye(6), err)
                idx = self.joint_index[side]
                q[7 + idx] = np.clip(q[7 + idx] + step, self.lower[idx], self.upper[idx])
            if residual < self.tolerance:
                break
        return q, residual
