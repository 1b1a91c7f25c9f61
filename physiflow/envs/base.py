"""Shared dm_control task machinery for the G1: PD targets, action delay, pushes, proprioception, faults."""

from __future__ import annotations

import abc

import dm_env
import numpy as np
import torch
from dm_control.rl import control
from dm_control.rl.control import PhysicsError
from dm_control.suite import base
from dm_env import specs

from physiflow.envs.batch import ControlBatch, PhysicsBatch
from physiflow.envs.config import NUM_JOINTS, PROPRIO_DIM, ControlConfig, action_bounds
from physiflow.envs.physics import G1Physics

__all__ = ["NUM_JOINTS", "PROPRIO_DIM", "ControlConfig", "G1Environment", "G1Task", "check_action"]


class G1Task(base.Task):
    """Base of the G1 tasks: actions are 29 joint-position targets for the PD servos (see subclasses for
    how an action maps to targets), delayed by the episode's action delay; pushes and proprioception
    noise come from :class:`DomainRandomization`. The control side runs as a
    :class:`~physiflow.envs.batch.ControlBatch` of one env (``self.control``), the state is read through a
    :class:`~physiflow.envs.batch.PhysicsBatch` of one (``self.physics_view(physics)``), as in a batch."""

    def __init__(self, config: ControlConfig, random=None):
        super().__init__(random=random)
        self.config = config
        self.control = ControlBatch(config, [self.random])
        self.diverged = False
        self.action_clipped = False  # whether the last step's action was outside action_bounds (and clipped)
        self._view: PhysicsBatch | None = None
        self._step_state: dict[str, torch.Tensor] | None = None  # this step's state, once read

    simulates_dynamics = True  # False: the task sets states itself and the environment only runs kinematics
    _ROW = np.zeros(1, dtype=int)

    @property
    def params(self) -> dict[str, np.ndarray]:
        """This episode's domain-randomisation parameters."""
        return self.control.params[0]

    def physics_view(self, physics: G1Physics) -> PhysicsBatch:
        """``physics`` as a batch of one (rebuilt when its model changes)."""
        if self._view is None or self._view.models[0] is not physics.model.ptr:
            self._view = PhysicsBatch([physics.model.ptr], [physics.data.ptr], substeps=self.config.substeps,
                                      **self.batch_bodies(physics))
            self._action_bounds = action_bounds(self.config, *self._view.joint_ranges())  # fixed per model
        return self._view

    def batch_bodies(self, physics: G1Physics) -> dict[str, np.ndarray]:
        """The ``bodies`` and ``feet`` whose state the task reads (see :class:`PhysicsBatch`)."""
        index = physics.indices()
        return {"bodies": index.bodies[:1], "feet": index.bodies[:0]}

    def state(self, physics: G1Physics) -> dict[str, torch.Tensor]:
        """The state the task reads now, as a batch of one (``[1, ...]`` tensors, read once per step; they view
        a buffer the next read overwrites)."""
        if self._step_state is None:
            view = self.physics_view(physics)
            view.refresh(self._ROW)
            self._step_state = {k: torch.from_numpy(v) for k, v in view.state.items()}
        return self._step_state

    # ----------------------------------------------------------------- episode
    def initialize_episode(self, physics: G1Physics) -> None:
        view = self.physics_view(physics)
        view.randomize(self._ROW, self.control.sample_randomization(self._ROW))
        self.diverged = self.action_clipped = False
        self._set_initial_state(physics)
        self._step_state = None
        targets = self.control.start(self._ROW, self.state(physics))
        physics.set_joint_targets(targets[0].numpy())
        # base.Task.initialize_episode runs after_step for the reward colours; ours would also record a second
        # proprioception frame of the start state, which control.start has just written
        base.Task.after_step(self, physics)

    @abc.abstractmethod
    def _set_initial_state(self, physics: G1Physics) -> None:
        """Put the robot where the episode starts (each task decides)."""

    @property
    def last_action(self) -> np.ndarray:
        return self.control.last_action[0].numpy()

    # ----------------------------------------------------------------- actions
    def action_bounds(self, physics: G1Physics) -> tuple[np.ndarray, np.ndarray]:
        """The actions' range (:func:`~physiflow.envs.config.action_bounds`); outside it they are clipped and
        ``action_clipped`` is set for the step."""
        self.physics_view(physics)
        return self._action_bounds

    def action_spec(self, physics: G1Physics) -> specs.BoundedArray:
        low, high = self.action_bounds(physics)
        return specs.BoundedArray(shape=(NUM_JOINTS,), dtype=np.float64, minimum=low, maximum=high, name="action")

    def action_to_targets(self, action: np.ndarray, physics: G1Physics) -> np.ndarray:
        """Joint-position targets of an action (absolute by default)."""
        return action

    def before_step(self, action, physics: G1Physics) -> None:
        self._step_state = None  # the physics will move
        action = check_action(action)
        low, high = self.action_bounds(physics)
        clipped = np.clip(action, low, high)
        self.action_clipped = bool((clipped != action).any())
        action = clipped
        targets = torch.as_tensor(self.action_to_targets(action, physics))[None]
        applied, pushed, kicks = self.control.act(targets, torch.as_tensor(action)[None],
                                                  np.array([physics.data.time]))
        physics.set_joint_targets(applied[0].numpy())
        if len(pushed):
            physics.data.qvel[0:2] += kicks[0]

    def after_step(self, physics: G1Physics) -> None:
        """A ``PhysicsError`` when the physics diverged (see :class:`G1Environment`); else the step's
        proprioception is recorded and ``base.Task`` runs (reward colours)."""
        if physics.is_diverged(self.config.max_speed):
            raise PhysicsError(f"the G1 diverged (NaN, or a speed above max_speed={self.config.max_speed})")
        self.control.record(self.state(physics))
        super().after_step(physics)

    # ----------------------------------------------------------------- observations
    def proprio_history(self) -> np.ndarray:
        """Stacked proprioception ``[history * 93]``, newest frame first."""
        return self.control.proprio()[0].numpy()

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

    A divergence (MuJoCo's instability warning, NaN, or speeds above the task's ``max_speed``: the task's
    ``after_step`` raises ``PhysicsError`` before any reward or observation is computed) ends the episode
    with discount 0 and the task's ``diverged`` flag set; the returned observation is the last valid one, so
    no NaN leaves the environment, and the next step starts a new episode. An episode that ends otherwise
    calls the task's ``end_episode(discount)``. A task that does not simulate dynamics (kinematic playback)
    gets a physics whose ``step`` only recomputes the derived quantities (:attr:`G1Physics.kinematic`).
    """

    def __init__(self, physics: G1Physics, task: G1Task, **kwargs):
        super().__init__(physics, task, **kwargs)
        physics.kinematic = not task.simulates_dynamics
        self._last_observation = None
        self._diverged = False

    def step(self, action):
        if self._diverged:
            return self.reset()
        try:
            timestep = super().step(action)
        except PhysicsError:
            self.task.diverged = self._diverged = True
            return dm_env.TimeStep(dm_env.StepType.LAST, 0.0, 0.0, self._last_observation)
        if not timestep.first():
            self._last_observation = timestep.observation
            if timestep.last():
                self.task.end_episode(timestep.discount)
        return timestep

    def reset(self):
        self._diverged = False
        timestep = super().reset()
        self._last_observation = timestep.observation
        return timestep
