"""Factories in the style of dm_control's suite: ``make_dm_env`` (dm_env) and ``make_env`` (TorchRL)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import dm_env
import mujoco
import numpy as np
import torch

from physiflow.envs.base import G1Environment
from physiflow.envs.contacts import apply_physics_presets
from physiflow.envs.physics import build_physics
from physiflow.envs.scene import SceneConfig, SceneTask
from physiflow.envs.scene_layout import add_scene, add_seat, set_camera
from physiflow.envs.torchrl_env import DMControlBatchEnv
from physiflow.envs.tracking import TrackingConfig, TrackingTask, default_tracking_clips
from physiflow.envs.tracking_env import TrackingEnv
from physiflow.motion.clip import MotionClip
from physiflow.motion.library import MotionLibrary
from physiflow.robot.g1 import EGO_CAMERA, add_ground_plane, attach_pd_servos, g1_spec

TASK_NAMES = ("tracking", "scene")


def _split_config(config_type, cfg: dict[str, Any]):
    names = {f.name for f in dataclasses.fields(config_type)}
    unknown = sorted(set(cfg) - names)
    if unknown:
        raise ValueError(f"unknown configuration keys {unknown} for {config_type.__name__}; known: {sorted(names)}")
    return config_type(**cfg)


def _library(motions: Sequence[MotionClip] | MotionLibrary | None) -> MotionLibrary:
    if isinstance(motions, MotionLibrary):
        return motions
    if isinstance(motions, (str, Path)):
        raise ValueError(f"motions must be MotionClips or a MotionLibrary, got the path {str(motions)!r}: read it "
                         "first, e.g. motions=[MotionClip.from_csv(path, fps=60)] or read_clips(folder)")
    if motions is not None and not all(isinstance(m, MotionClip) for m in motions):
        kinds = sorted({type(m).__name__ for m in motions if not isinstance(m, MotionClip)})
        raise ValueError(f"motions must be MotionClips or a MotionLibrary; got items of type {kinds}")
    return MotionLibrary(list(motions) if motions is not None else list(default_tracking_clips()), with_bodies=False)


def tracking_spec(config: TrackingConfig) -> mujoco.MjSpec:
    """The tracking scene: the G1 with PD servos on a floor with a chair, physics at ``config.timestep``."""
    spec = g1_spec()
    add_ground_plane(spec)
    add_seat(spec)  # where the seated tasks' motions sit (hidden for the others)
    attach_pd_servos(spec, config.pd_gains)
    apply_physics_presets(spec, contacts=config.contacts, solver=config.solver)
    spec.option.timestep = config.timestep
    return spec


def tracking_env(*, seed: int = 0, motions=None, **cfg) -> G1Environment:
    """The motion-tracking dm_control environment (policy at ``control_dt``, PD at ``timestep``)."""
    config = _split_config(TrackingConfig, cfg)
    physics = build_physics(tracking_spec(config))
    task = TrackingTask(_library(motions), config, random=np.random.RandomState(seed))
    return G1Environment(physics, task, n_sub_steps=config.substeps)


def batched_tracking_env(*, num_envs: int, seed: int = 0, motions=None, device: str | torch.device = "cpu",
                         num_threads: int | None = None, backend: str = "mujoco",
                         assist_scale: torch.Tensor | None = None, **cfg) -> TrackingEnv:
    """The motion-tracking task for ``num_envs`` G1s as one TorchRL env (:class:`TrackingEnv`) on ``backend``
    (``"mujoco"`` or ``"warp"``); ``assist_scale``: see :class:`TrackingEnv`."""
    config = _split_config(TrackingConfig, cfg)
    if backend == "warp" and config.contacts != "full":
        raise ValueError(f"contacts={config.contacts!r}: the warp backend randomises geom friction only, not the "
                         "explicit pairs' friction; use contacts='full' with backend='warp'")
    spec = tracking_spec(config)
    # C MuJoCo: one model per env (randomisation writes per-env fields); Warp: one model, per-world fields
    models = [spec.compile() for _ in range(num_envs)] if backend == "mujoco" else [spec.compile()] * num_envs
    return TrackingEnv(models, _library(motions), config, seed=seed, device=device, num_threads=num_threads,
                       backend=backend, assist_scale=assist_scale)


def scene_env(*, seed: int = 0, motion_source=None, **cfg) -> G1Environment:
    """The VLA scene dm_control environment (see :class:`SceneConfig`); ``motion_source(task, seed)`` may
    replace the synthesizer (it returns a :class:`~physiflow.motion.SynthesizedMotion`)."""
    config = _split_config(SceneConfig, cfg)
    spec = g1_spec()
    add_scene(spec, num_exo=config.num_exo, image_size=config.image_size)
    attach_pd_servos(spec, config.pd_gains)
    spec.option.timestep = config.timestep
    physics = build_physics(spec)
    set_camera(physics.model.ptr, EGO_CAMERA, pitch_deg=config.ego_pitch_deg, fovy_deg=config.ego_fovy_deg)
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
             seed: int = 0, **cfg) -> DMControlBatchEnv | TrackingEnv:
    """A TorchRL environment of ``num_envs`` G1s on ``task`` (``"tracking"`` or ``"scene"``).

    Keys (tracking, a :class:`TrackingEnv`): ``("observation", "student")``, ``("observation", "teacher")``,
    ``("observation", "reference_joint_pos")``, ``("metrics", ...)``, ``("reward_terms", ...)``,
    ``"diverged"``; actions are the 29 joint targets (residual on the reference by default, see
    :class:`TrackingConfig`); ``num_threads`` sets the threads stepping its physics; ``backend="warp"`` runs
    all envs as one MuJoCo Warp model on ``device`` (the ``warp`` extra; ``backend="mujoco"``, C MuJoCo, by
    default).
    Keys (scene): ``("observation", "proprio")``, ``("observation", "state")``, ``("reference", "state")``,
    ``("reference", "future")``, ``"instruction"`` (text), ``"task_id"``, ``"success"``, ``"fallen"``,
    ``"diverged"`` and with ``from_pixels`` ``("pixels", "ego")``, ``("pixels", "exo")``; actions are 29
    absolute joint targets, or 38-d states with ``mode="kinematic"``.
    """
    if not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
    if task == "tracking" and from_pixels:
        raise ValueError("the tracking task has no cameras; use task='scene' for pixels")
    if task == "tracking":
        return batched_tracking_env(num_envs=num_envs, seed=seed, device=device, **cfg)
    if task == "scene":
        return DMControlBatchEnv(lambda s: scene_env(seed=s, from_pixels=from_pixels, **cfg), num_envs=num_envs,
                                 seed=seed, device=device)
    raise ValueError(f"unknown task {task!r}; expected one of {list(TASK_NAMES)}")
