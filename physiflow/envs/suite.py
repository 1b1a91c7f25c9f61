"""Factories in the style of dm_control's suite: ``make_dm_env`` (dm_env) and ``make_env`` (TorchRL)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import dm_env
import numpy as np
import torch

from physiflow.envs.base import G1Environment
from physiflow.envs.physics import build_physics
from physiflow.envs.scene import SceneConfig, SceneTask
from physiflow.envs.scene_layout import add_scene
from physiflow.envs.torchrl_env import G1Env
from physiflow.envs.tracking import TrackingConfig, TrackingTask, default_tracking_clips
from physiflow.motion.clip import MotionClip
from physiflow.motion.library import MotionLibrary
from physiflow.robot.g1 import add_ground_plane, attach_pd_servos, g1_spec

TASK_NAMES = ("tracking", "scene")


class _FlatObservation(dm_env.Environment):
    """Nested names for TorchRL: ``student`` -> ``observation/student``, metrics -> ``metrics/<name>``."""

    METRICS = ("joint_error_rad", "body_pos_error_m", "body_pos_error_world_m")

    def __init__(self, env: G1Environment):
        self._env = env

    @property
    def task(self):
        return self._env.task

    @property
    def physics(self):
        return self._env.physics

    def _map(self, timestep: dm_env.TimeStep) -> dm_env.TimeStep:
        obs = timestep.observation
        out = {f"observation/{k}": v for k, v in obs.items() if k != "metrics"}
        out.update({f"metrics/{name}": obs["metrics"][i : i + 1] for i, name in enumerate(self.METRICS)})
        return timestep._replace(observation=out)

    def reset(self):
        return self._map(self._env.reset())

    def step(self, action):
        return self._map(self._env.step(action))

    def advance(self, action) -> dm_env.TimeStep | None:
        """See :meth:`G1Environment.advance`."""
        timestep = self._env.advance(action)
        return None if timestep is None else self._map(timestep)

    @staticmethod
    def finish_batch(envs: list[_FlatObservation]) -> list[dm_env.TimeStep]:
        """See :meth:`G1Environment.finish_batch`."""
        return [e._map(t) for e, t in zip(envs, G1Environment.finish_batch([e._env for e in envs]), strict=True)]

    def observation_spec(self):
        return self._map(dm_env.TimeStep(None, None, None, self._env.observation_spec())).observation

    def action_spec(self):
        return self._env.action_spec()


def _split_config(config_type, cfg: dict[str, Any]):
    names = {f.name for f in dataclasses.fields(config_type)}
    unknown = sorted(set(cfg) - names)
    if unknown:
        raise ValueError(f"unknown configuration keys {unknown} for {config_type.__name__}; known: {sorted(names)}")
    return config_type(**cfg)


def _library(motions: Sequence[MotionClip] | MotionLibrary | None) -> MotionLibrary:
    if isinstance(motions, MotionLibrary):
        return motions
    return MotionLibrary(list(motions) if motions is not None else list(default_tracking_clips()), with_bodies=False)


def tracking_env(*, seed: int = 0, motions=None, **cfg) -> G1Environment:
    """The motion-tracking dm_control environment (policy at ``control_dt``, PD at ``timestep``)."""
    config = _split_config(TrackingConfig, cfg)
    spec = g1_spec()
    add_ground_plane(spec)
    attach_pd_servos(spec)
    spec.option.timestep = config.timestep
    physics = build_physics(spec)
    task = TrackingTask(_library(motions), config, random=np.random.RandomState(seed))
    return G1Environment(physics, task, n_sub_steps=config.substeps)


def scene_env(*, seed: int = 0, motion_source=None, **cfg) -> G1Environment:
    """The VLA scene dm_control environment (see :class:`SceneConfig`); ``motion_source(task, seed)`` may
    replace the synthesizer (it returns a :class:`~physiflow.motion.SynthesizedMotion`)."""
    config = _split_config(SceneConfig, cfg)
    spec = g1_spec()
    add_scene(spec, num_exo=config.num_exo, image_size=config.image_size)
    attach_pd_servos(spec)
    spec.option.timestep = config.timestep
    physics = build_physics(spec)
    task = SceneTask(config, random=np.random.RandomState(seed), motion_source=motion_source)
    return G1Environment(physics, task, n_sub_steps=config.substeps)


def make_dm_env(task: str, *, seed: int = 0, **cfg) -> dm_env.Environment:
    """The dm_control ``control.Environment`` of ``task`` (``"tracking"`` or ``"scene"``).

    ``cfg``: ``motions`` (clips or a :class:`MotionLibrary`; default: one synthesized clip per task) and
    the fields of :class:`TrackingConfig` for tracking; the fields of ``SceneConfig`` for scenes.
    """
    if task == "tracking":
        return tracking_env(seed=seed, **cfg)
    if task == "scene":
        return scene_env(seed=seed, **cfg)
    raise ValueError(f"unknown task {task!r}; expected one of {list(TASK_NAMES)}")


def make_env(task: str, *, num_envs: int = 1, from_pixels: bool = False, device: str | torch.device = "cpu",
             seed: int = 0, **cfg) -> G1Env:
    """A TorchRL environment of ``num_envs`` G1s on ``task`` (``"tracking"`` or ``"scene"``).

    Keys (tracking): ``("observation", "student")``, ``("observation", "teacher")``,
    ``("observation", "reference_joint_pos")``, ``("metrics", ...)``, ``"diverged"``; actions are the 29
    joint targets (residual on the reference by default, see :class:`TrackingConfig`).
    Keys (scene): ``("observation", "proprio")``, ``("observation", "state")``, ``("reference", "state")``,
    ``("reference", "future")``, ``"instruction"`` (text), ``"task_id"``, ``"success"``, ``"fallen"``,
    ``"diverged"`` and with ``from_pixels`` ``("pixels", "ego")``, ``("pixels", "exo")``; actions are 29
    absolute joint targets, or 38-d states with ``mode="kinematic"``.
    """
    if task == "tracking" and from_pixels:
        raise ValueError("the tracking task has no cameras; use task='scene' for pixels")
    if task == "tracking":
        library = _library(cfg.pop("motions", None))  # one library shared by the batch (adaptive sampling)
        return G1Env(lambda s: _FlatObservation(tracking_env(seed=s, motions=library, **cfg)),
                     num_envs=num_envs, seed=seed, device=device)
    if task == "scene":
        return G1Env(lambda s: scene_env(seed=s, from_pixels=from_pixels, **cfg), num_envs=num_envs, seed=seed,
                     device=device)
    raise ValueError(f"unknown task {task!r}; expected one of {list(TASK_NAMES)}")
