"""Shared dm_control task machinery for the G1: PD targets, action delay, pushes, proprioception, faults."""

from __future__ import annotations

import abc
import collections
import math
from dataclasses import dataclass, field

import dm_env
import numpy as np
from dm_control.rl import control
from dm_control.rl.control import PhysicsError
from dm_control.suite import base
from dm_env import specs

from physiflow.envs.physics import G1Physics
from physiflow.envs.randomization import DomainRandomization, NominalModel, apply_randomization
from physiflow.robot.g1 import G1_BODY_NAMES, G1_JOINT_NAMES

NUM_JOINTS = len(G1_JOINT_NAMES)
PROPRIO_DIM = 3 + 3 + 3 * NUM_JOINTS
"""One proprioception frame: gyro (3), gravity in the pelvis frame (3), joint pos, joint vel, last action (29 each)."""
_NOISE_SCALE = np.concatenate([np.full(3, 20.0), np.full(3, 5.0), np.ones(NUM_JOINTS), np.full(NUM_JOINTS, 50.0),
                               np.zeros(NUM_JOINTS)])


@dataclass(frozen=True)
class ControlConfig:
    """Rates, proprioception history, randomisation and fall detection shared by the G1 tasks."""

    control_dt: float = 0.02  # policy period (s): 50 Hz
    timestep: float = 0.001  # physics and PD period (s): 1 kHz
    history: int = 5  # proprioception frames stacked in the student observation (newest first)
    randomization: DomainRandomization = field(default_factory=DomainRandomization)
    fall_height: float = 0.3  # pelvis height (m) under which the robot has fallen
    max_speed: float = 100.0  # any |qvel| above this (m/s, rad/s) counts as a physics divergence

    @property
    def substeps(self) -> int:
        steps = self.control_dt / self.timestep
        if abs(steps - round(steps)) > 1e-9:
            raise ValueError(f"control_dt {self.control_dt} must be a multiple of timestep {self.timestep}")
        return round(steps)


class G1Task(base.Task):
    """Base of the G1 tasks: actions are 29 joint-position targets for the PD servos (see subclasses for
    how an action maps to targets), delayed by the episode's action delay; pushes and proprioception
    noise come from :class:`DomainRandomization`."""

    def __init__(self, config: ControlConfig, random=None):
        super().__init__(random=random)
        self.config = config
        self._nominal: NominalModel | None = None
        self.params: dict[str, np.ndarray] = {}
        self.diverged = False

    simulates_dynamics = True  # False: the task sets states itself and the environment only runs kinematics

    # ----------------------------------------------------------------- episode
    def initialize_episode(self, physics: G1Physics) -> None:
        if self._nominal is None or self._nominal.gainprm.shape != physics.model.ptr.actuator_gainprm.shape:
            self._nominal = NominalModel.of(physics)
        self.params = self.config.randomization.sample(self.random, NUM_JOINTS, len(G1_BODY_NAMES))
        apply_randomization(physics, self._nominal, self.params)
        self.diverged = False
        self._set_initial_state(physics)
        targets = physics.joint_pos().copy()
        physics.set_joint_targets(targets)
        self.last_action = np.zeros(NUM_JOINTS)
        self._pending = collections.deque([targets] * int(self.params["action_delay"][0]))
        self._history = collections.deque([self._proprio_frame(physics)] * self.config.history,
                                          maxlen=self.config.history)
        self._next_push = physics.data.time + self._push_gap()

    @abc.abstractmethod
    def _set_initial_state(self, physics: G1Physics) -> None:
        """Put the robot where the episode starts (each task decides)."""

    def _push_gap(self) -> float:
        return float(self.random.uniform(*self.config.randomization.push_interval_s))

    # ----------------------------------------------------------------- actions
    def action_spec(self, physics: G1Physics) -> specs.Array:
        return specs.Array(shape=(NUM_JOINTS,), dtype=np.float64, name="action")

    def action_to_targets(self, action: np.ndarray, physics: G1Physics) -> np.ndarray:
        """Joint-position targets of an action (absolute by default)."""
        return action

    def before_step(self, action, physics: G1Physics) -> None:
        action = check_action(action)
        targets = self.action_to_targets(action, physics)
        self._pending.append(targets)
        physics.set_joint_targets(self._pending.popleft())
        self.last_action = action
        self._maybe_push(physics)

    def _maybe_push(self, physics: G1Physics) -> None:
        speed = self.config.randomization.push_velocity
        if speed > 0 and physics.data.time >= self._next_push:
            angle = self.random.uniform(0, 2 * math.pi)
            magnitude = self.random.uniform(0, speed)
            physics.data.qvel[0:2] += magnitude * np.array([math.cos(angle), math.sin(angle)])
            self._next_push = physics.data.time + self._push_gap()

    def after_step(self, physics: G1Physics) -> None:
        self._history.appendleft(self._proprio_frame(physics))

    # ----------------------------------------------------------------- observations
    def _proprio_frame(self, physics: G1Physics) -> np.ndarray:
        rotation = physics.pelvis_rotation()
        gravity = -rotation[2]  # world -z in the pelvis frame: R^T @ (0, 0, -1)
        frame = np.concatenate([physics.root_ang_vel_local(), gravity, physics.joint_pos(), physics.joint_vel(),
                                getattr(self, "last_action", np.zeros(NUM_JOINTS))])
        noise = self.config.randomization.observation_noise
        if noise > 0:
            frame = frame + noise * _NOISE_SCALE * self.random.standard_normal(PROPRIO_DIM)
        return frame

    def proprio_history(self) -> np.ndarray:
        """Stacked proprioception ``[history * 93]``, newest frame first."""
        return np.concatenate(self._history)

    def end_episode(self, discount: float) -> None:
        """Called once when an episode ends without a divergence (discount 0: failure; 1: time-out)."""

    def fallen(self, physics: G1Physics) -> bool:
        return bool(physics.root_pos()[2] < self.config.fall_height)


def check_action(action) -> np.ndarray:
    """The action as a float64 ``[29]`` array, or a ``ValueError`` naming ``action`` and its shape."""
    array = np.asarray(action, dtype=np.float64)
    if array.shape != (NUM_JOINTS,):
        raise ValueError(f"action must have shape ({NUM_JOINTS},) (joint-position targets), got {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError(f"action holds non-finite values at joints {np.flatnonzero(~np.isfinite(array)).tolist()}")
    return array


class G1Environment(control.Environment):
    """``control.Environment`` that ends an episode on a physics divergence instead of raising.

    A divergence (MuJoCo's instability warning, NaN, or speeds above the task's ``max_speed``) ends the
    episode with discount 0 and the task's ``diverged`` flag set; the returned observation is the last
    valid one, so no NaN leaves the environment.

    A step is :meth:`advance` (action, physics, proprioception: per environment) then :meth:`finish_batch`
    (reward, observation, termination). A batch of environments can advance in parallel threads and finish
    together: tasks with a ``batch_outputs(tasks, physics)`` class method compute the batch's outputs in
    one vectorised pass.
    """

    def step(self, action):
        return self.advance(action) or self.finish_batch([self])[0]

    def advance(self, action) -> dm_env.TimeStep | None:
        """Apply ``action`` and step the physics. Returns the step's ``TimeStep`` when it is already decided
        (a reset, or a divergence), else ``None``: :meth:`finish_batch` completes it."""
        if self._reset_next_step:
            return self.reset()
        task, physics = self._task, self._physics
        task.before_step(action, physics)
        try:
            if task.simulates_dynamics:
                self._physics.step(self._n_sub_steps)
            else:
                self._physics.forward()  # the task set the state itself (kinematic playback)
            diverged = physics.is_diverged(task.config.max_speed)
        except PhysicsError:
            diverged = True
        if diverged:
            task.diverged = True
            self._reset_next_step = True
            return dm_env.TimeStep(dm_env.StepType.LAST, 0.0, 0.0, self._last_observation)
        task.after_step(physics)
        return None

    @staticmethod
    def finish_batch(envs: list[G1Environment]) -> list[dm_env.TimeStep]:
        """The ``TimeStep`` of each advanced environment (all on the same task class)."""
        if not envs:
            return []
        batch = getattr(type(envs[0].task), "batch_outputs", None)
        if batch is None:
            outputs = [(e.task.get_reward(e.physics), e.task.get_observation(e.physics),
                        e.task.get_termination(e.physics)) for e in envs]
        else:
            outputs = batch([e.task for e in envs], [e.physics for e in envs])
        return [env._conclude(*out) for env, out in zip(envs, outputs, strict=True)]

    def _conclude(self, reward: float, observation, termination: float | None) -> dm_env.TimeStep:
        self._step_count += 1
        self._last_observation = observation
        discount = 1.0 if self._step_count >= self._step_limit else termination
        if discount is not None:
            self._task.end_episode(discount)
            self._reset_next_step = True
            return dm_env.TimeStep(dm_env.StepType.LAST, reward, discount, observation)
        return dm_env.TimeStep(dm_env.StepType.MID, reward, 1.0, observation)

    def reset(self):
        timestep = super().reset()
        self._last_observation = timestep.observation
        return timestep
