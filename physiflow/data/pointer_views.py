"""Pointer views: ego images of the scenes with where the object an instruction names lies in each.

The VLA dataset (:mod:`physiflow.data.vla_dataset`) records views along the ground-truth paths of a few hundred
scenes: too few layouts to teach a network where "the blue bottle" is in a scene it has not seen, and none of
the views a robot meets once it leaves the path. This generator draws many scenes cheaply, because it needs no
motion: each scene's task motion is planned without its leg IK (:func:`~physiflow.motion.synth.plan_motion`),
the room is laid out around the planned path as the scene task lays it out
(:func:`~physiflow.envs.scene_layout.sample_layout`), and the robot is placed, standing, at poses drawn along
the path and up to ``offset_m`` and ``yaw_deg`` off it. Each view records:

* ``ego`` ``[S, S, 3]`` uint8: the ego image (the scenes' ego camera);
* ``qpos`` ``[36]``: the robot's pose (root position, wxyz quaternion, joints), from which the camera follows;
* ``uv`` ``[2]``: the object's image position (:func:`~physiflow.envs.scene_layout.image_coordinates`, in
  [-1, 1]) and ``visible``: it is inside the image and the first surface on the camera's ray to it is the
  object's own;
* ``goal`` ``[2]``: the object's point in the robot's heading frame (metres), ``task_id`` and ``scene``.

Storage: one ``TensorDict.memmap`` folder written under a temporary name and renamed when complete, with
``views.json`` (the config, the instructions by scene, the throughput): a reader never sees a partial set.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import mujoco
import numpy as np
import torch
from tensordict import TensorDict
from tqdm import tqdm

from physiflow.data.vla_dataset import scene_seed
from physiflow.envs import make_dm_env
from physiflow.envs.scene_layout import (
    EGO_FOVY_DEG,
    EGO_PITCH_DEG,
    apply_layout,
    check_camera_fovy,
    check_camera_pitch,
    goal_object_point,
    image_coordinates,
    sample_layout,
)
from physiflow.modules.checkpoint import config_from_dict
from physiflow.motion.synth import plan_motion
from physiflow.motion.tasks import TASKS, goal_in_heading_frame, task_id, task_spec
from physiflow.robot.g1 import EGO_CAMERA, stand_qpos

POINTED_TASKS = tuple(t for t in TASKS if task_spec(t).walks_to_object)
"""The tasks whose instruction names an object the robot walks to."""
VIEWS_FILE = "views.json"
VISIBLE_SLACK_M = 0.4
"""A ray to the object's point that stops this much short of it still counts as reaching the object (the point
is the object's centre, inside it; the largest items are about this deep)."""


@dataclass(frozen=True)
class PointerViewsConfig:
    """What :func:`generate_pointer_views` draws: ``scenes`` layouts (tasks in turn from ``tasks``), each seen
    from ``views_per_scene`` poses; a pose is a point of the planned path moved up to ``offset_m`` and turned up
    to ``yaw_deg`` (a quarter of the views keep the path's pose exactly)."""

    scenes: int = 1000
    views_per_scene: int = 16
    seed: int = 0
    image_size: int = 96
    ego_pitch_deg: float = EGO_PITCH_DEG
    ego_fovy_deg: float = EGO_FOVY_DEG
    offset_m: float = 1.0
    yaw_deg: float = 60.0
    path_wander_deg: float = 40.0
    tasks: tuple[str, ...] = POINTED_TASKS

    def __post_init__(self):
        for name in ("scenes", "views_per_scene", "image_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"PointerViewsConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.offset_m < 0 or not 0 <= self.yaw_deg <= 180:
            raise ValueError(f"PointerViewsConfig: offset_m must be >= 0 and yaw_deg in [0, 180], got {self}")
        unknown = [t for t in self.tasks if t not in POINTED_TASKS]
        if unknown or not self.tasks:
            raise ValueError(f"PointerViewsConfig.tasks: expected some of {POINTED_TASKS}, got {self.tasks}")
        check_camera_pitch(self.ego_pitch_deg)
        check_camera_fovy(self.ego_fovy_deg)


def _poses(rng: np.random.RandomState, path: np.ndarray, config: PointerViewsConfig) -> np.ndarray:
    """``[V, 3]`` robot poses (x, y, yaw) drawn along ``path [T, 5]`` (pelvis x, y, z, pitch, yaw)."""
    frames = rng.randint(len(path), size=config.views_per_scene)
    radius = config.offset_m * np.sqrt(rng.rand(len(frames)))
    angle = rng.uniform(-math.pi, math.pi, len(frames))
    turn = np.radians(rng.uniform(-config.yaw_deg, config.yaw_deg, len(frames)))
    exact = rng.rand(len(frames)) < 0.25
    radius[exact], turn[exact] = 0.0, 0.0
    xy = path[frames, :2] + radius[:, None] * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    return np.column_stack([xy, path[frames, 4] + turn])


def _object_view(model, data, camera: int, point: np.ndarray, fovy: float) -> tuple[np.ndarray, bool]:
    """The object's image position ``[2]`` and whether the camera sees it (in the image, nothing in between)."""
    cam_pos, cam_mat = data.cam_xpos[camera].copy(), data.cam_xmat[camera].copy()
    uv, depth = image_coordinates(point[None], cam_pos, cam_mat, fovy)
    inside = bool(depth[0] > 0 and np.all(np.abs(uv[0]) <= 1))
    if not inside:
        return np.zeros(2), False
    offset = point - cam_pos
    distance = float(np.linalg.norm(offset))
    hit = mujoco.mj_ray(model, data, cam_pos, offset / distance, None, 1, -1, np.zeros(1, np.int32))
    return uv[0], bool(hit < 0 or hit >= distance - VISIBLE_SLACK_M)


def _scene_views(env, index: int, config: PointerViewsConfig) -> tuple[dict[str, np.ndarray], str]:
    """The views of scene ``index`` and its instruction."""
    task = config.tasks[index % len(config.tasks)]
    seed = scene_seed(config.seed, index)
    rng = np.random.RandomState(seed)
    planned = plan_motion(task, seed=seed, path_wander_deg=config.path_wander_deg)
    path = planned.builder.pelvis_path
    physics = env.physics
    model, data = physics.model.ptr, physics.data.ptr
    apply_layout(model, sample_layout(rng, planned.metadata, path[:, :2]))
    point = goal_object_point(planned.metadata)
    renderer = env.task.renderer(physics)
    camera, fovy = model.camera(EGO_CAMERA).id, float(model.cam_fovy[model.camera(EGO_CAMERA).id])
    qpos = stand_qpos(model)
    out = {k: [] for k in ("ego", "qpos", "uv", "visible", "goal")}
    for x, y, yaw in _poses(rng, path, config):
        qpos[:2], qpos[3:7] = (x, y), (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        data.qpos[: len(qpos)] = qpos
        mujoco.mj_kinematics(model, data)
        mujoco.mj_camlight(model, data)
        uv, visible = _object_view(model, data, camera, point, fovy)
        renderer.update_scene(data, camera=EGO_CAMERA)
        out["ego"].append(renderer.render().copy())
        out["qpos"].append(qpos.copy())
        out["uv"].append(uv)
        out["visible"].append(visible)
        out["goal"].append(goal_in_heading_frame(point[:2], np.array([[x, y]]), np.array([yaw]))[0])
    views = {k: np.stack(v) for k, v in out.items()}
    views["task_id"] = np.full(len(views["uv"]), task_id(task))
    views["scene"] = np.full(len(views["uv"]), index)
    return views, planned.instruction


def generate_pointer_views(root: str | Path, config: PointerViewsConfig | None = None, *,
                           progress: bool = True) -> Path:
    """Write ``config.scenes`` scenes' views to ``root`` (see the module docstring); returns ``root``. An
    existing ``root`` is refused: the set is written whole or not at all."""
    config = config or PointerViewsConfig()
    root = Path(root)
    if root.exists():
        raise FileExistsError(f"pointer views: {root} already exists (the set is written whole; remove it first)")
    env = make_dm_env("scene", seed=config.seed, scene_task=config.tasks[0], from_pixels=True, mode="kinematic",
                      image_size=config.image_size, ego_pitch_deg=config.ego_pitch_deg,
                      ego_fovy_deg=config.ego_fovy_deg)
    env.reset()
    start, parts, instructions = time.time(), [], []
    for index in tqdm(range(config.scenes), desc="pointer views", unit="scene", disable=not progress):
        views, instruction = _scene_views(env, index, config)
        parts.append(views)
        instructions.append(instruction)
    env.task.close_renderer()
    joined = {k: torch.from_numpy(np.concatenate([p[k] for p in parts])) for k in parts[0]}
    joined["qpos"], joined["uv"], joined["goal"] = (joined[k].float() for k in ("qpos", "uv", "goal"))
    partial = root.with_name(f".{root.name}.{os.getpid()}.partial")
    shutil.rmtree(partial, ignore_errors=True)
    TensorDict(joined, batch_size=[len(joined["uv"])]).memmap(partial)
    summary = {"config": asdict(config), "instructions": instructions, "views": len(joined["uv"]),
               "visible": int(joined["visible"].sum()), "seconds": round(time.time() - start, 1)}
    (partial / VIEWS_FILE).write_text(json.dumps(summary, indent=1))
    os.replace(partial, root)
    return root


class PointerViews:
    """Reader of :func:`generate_pointer_views`' output: ``data`` (the memory-mapped views), ``instructions``
    (one per view) and ``config``."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        if not (self.root / VIEWS_FILE).is_file():
            raise FileNotFoundError(f"no pointer views at {self.root} (missing {VIEWS_FILE})")
        summary = json.loads((self.root / VIEWS_FILE).read_text())
        self.config = config_from_dict(PointerViewsConfig, summary["config"], source=self.root / VIEWS_FILE)
        self.data = TensorDict.load_memmap(self.root)
        by_scene = summary["instructions"]
        self.instructions = [by_scene[int(s)] for s in self.data["scene"]]

    def __len__(self) -> int:
        return self.data.shape[0]
