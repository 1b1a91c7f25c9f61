"""``G1Physics``: dm_control ``Physics`` of the G1 (plus props) with named accessors for its state.

Control and physics rates: the policy acts every ``control_dt`` (default 0.02 s = 50 Hz) by setting the
joint-position targets of the PD servos (:func:`physiflow.robot.attach_pd_servos`); the servos run inside
``mj_step`` at the physics rate (default ``timestep`` 0.001 s = 1 kHz), so one control step is
``control_dt / timestep`` physics steps in C with no Python in between. 1 kHz matches the real G1's PD
loop and keeps the stiff ankle servos (kp 200) stable with the implicitfast integrator; training runs at
200 Hz (``timestep=0.005``, 4 substeps, the BeyondMimic/mjlab setting), which stays stable with the default
gains (``python -m physiflow.bench env`` measures the rates).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from dm_control import mujoco as dm_mujoco
from dm_control.mujoco.wrapper import core

from physiflow.robot.g1 import G1_BODY_NAMES, G1_JOINT_NAMES


@dataclass(frozen=True)
class G1Indices:
    """Where the G1's parts sit in a compiled model (props may add bodies and joints after the robot's)."""

    bodies: np.ndarray  # [30] body ids in G1_BODY_NAMES order
    qpos: slice | np.ndarray  # the 29 joints' qpos addresses
    qvel: slice | np.ndarray  # the 29 joints' dof addresses
    actuators: slice | np.ndarray  # the 29 servos in G1_JOINT_NAMES order
    pelvis: int
    torso: int

    @classmethod
    def of(cls, m: mujoco.MjModel) -> G1Indices:
        return cls(bodies=np.array([m.body(b).id for b in G1_BODY_NAMES]),
                   qpos=_as_slice(np.array([m.jnt_qposadr[m.joint(j).id] for j in G1_JOINT_NAMES])),
                   qvel=_as_slice(np.array([m.jnt_dofadr[m.joint(j).id] for j in G1_JOINT_NAMES])),
                   actuators=_as_slice(np.array([m.actuator(j.removesuffix("_joint")).id for j in G1_JOINT_NAMES])),
                   pelvis=m.body("pelvis").id, torso=m.body("torso_link").id)


class G1Physics(dm_mujoco.Physics):
    """Physics with G1 accessors. Body/joint indices are resolved once per model (:meth:`indices`).

    With :attr:`kinematic` set (kinematic playback: the task sets the state itself), :meth:`step` only
    recomputes the derived quantities (``mj_forward``)."""

    kinematic = False

    def step(self, nstep: int = 1) -> None:
        if self.kinematic:
            self.forward()
        else:
            super().step(nstep)

    def indices(self) -> G1Indices:
        cache = getattr(self, "_g1_indices", None)
        if cache is None or cache[0] is not self.model.ptr:
            cache = (self.model.ptr, G1Indices.of(self.model.ptr))
            self._g1_indices = cache
        return cache[1]

    # root (free joint: qpos[0:7], qvel[0:6] with angular velocity in the pelvis frame)
    def root_pos(self) -> np.ndarray:
        return self.data.qpos[0:3]

    def root_quat(self) -> np.ndarray:
        return self.data.qpos[3:7]

    def root_lin_vel_world(self) -> np.ndarray:
        return self.data.qvel[0:3]

    def root_ang_vel_local(self) -> np.ndarray:
        """Pelvis angular velocity in the pelvis frame (what the IMU gyro measures)."""
        return self.data.qvel[3:6]

    def joint_pos(self) -> np.ndarray:
        return self.data.qpos[self.indices().qpos]

    def joint_vel(self) -> np.ndarray:
        return self.data.qvel[self.indices().qvel]

    def is_diverged(self, max_speed: float = 100.0) -> bool:
        """True when the state holds NaN/inf or a joint or root speed above ``max_speed`` (rad/s or m/s)."""
        qvel = self.data.qvel
        return not (np.isfinite(self.data.qpos).all() and np.abs(qvel).max() < max_speed)

    def body_pos(self, indices: np.ndarray | None = None) -> np.ndarray:
        """World positions ``[K, 3]`` of G1 bodies (``indices`` into G1_BODY_NAMES; all 30 by default)."""
        bodies = self.indices().bodies
        return self.data.xpos[bodies if indices is None else bodies[indices]]

    def pelvis_rotation(self) -> np.ndarray:
        """Pelvis rotation matrix ``[3, 3]`` (world from pelvis)."""
        return self.data.xmat[self.indices().pelvis].reshape(3, 3)

    def set_joint_targets(self, targets: np.ndarray) -> None:
        """PD servo targets (rad) in G1_JOINT_NAMES order."""
        self.data.ctrl[self.indices().actuators] = targets

    def set_state(self, qpos: np.ndarray, qvel: np.ndarray) -> None:
        self.data.qpos[:] = qpos
        self.data.qvel[:] = qvel
        mujoco.mj_forward(self.model.ptr, self.data.ptr)


def _as_slice(indices: np.ndarray) -> slice | np.ndarray:
    """A slice when ``indices`` are contiguous (cheap views), else the index array."""
    if np.all(np.diff(indices) == 1):
        return slice(int(indices[0]), int(indices[-1]) + 1)
    return indices


def build_physics(spec: mujoco.MjSpec) -> G1Physics:
    """Compile ``spec`` and wrap it as a :class:`G1Physics`."""
    return G1Physics.from_model(core.MjModel(spec.compile()))
