"""Kinematic helpers for motion data on the built-in G1 model (feet, cached model)."""

from __future__ import annotations

import functools

import mujoco
import numpy as np
import torch

from physiflow.robot.conventions import quat_apply
from physiflow.robot.g1 import G1_BODY_NAMES, load_g1_model

FOOT_GEOMS = ("left_foot", "right_foot")
PELVIS_SEAT_OFFSET = 0.15
"""Height of the pelvis origin above a seat when seated upright (the underside of the pelvis box)."""
SEAT_SETBACK = 0.12
"""How far (m) behind the point where the pelvis sits (a motion's seat position) the chair's centre stands: the
pelvis sits on the front half of the seat, so that the feet can stand just in front of its edge while the
weight moves between the seat and the feet."""


@functools.cache
def shared_model() -> mujoco.MjModel:
    """The built-in G1 model, loaded once per process (read-only use)."""
    return load_g1_model()


@functools.cache
def _sole_corners() -> tuple[np.ndarray, np.ndarray]:
    """Body indices ``[2]`` (in G1_BODY_NAMES) of the feet and their sole corners ``[2, 4, 3]`` in body frame."""
    model = shared_model()
    bodies, corners = [], []
    for name in FOOT_GEOMS:
        geom = model.geom(name)
        if geom.type[0] != mujoco.mjtGeom.mjGEOM_BOX or np.any(geom.quat != [1, 0, 0, 0]):
            raise ValueError(f"foot geom {name} must be an axis-aligned box")
        half = geom.size
        xy = np.array([[sx, sy] for sx in (-1, 1) for sy in (-1, 1)]) * half[:2]
        z = np.full((4, 1), -half[2])
        corners.append(geom.pos + np.concatenate([xy, z], axis=1))
        bodies.append(G1_BODY_NAMES.index(model.body(geom.bodyid[0]).name))
    return np.array(bodies), np.stack(corners)


def sole_points(body_pos: np.ndarray, body_quat: np.ndarray) -> np.ndarray:
    """World sole corners ``[T, 2, 4, 3]`` (left, right foot) from body poses ``[T, 30, 3]``, ``[T, 30, 4]``."""
    bodies, corners = _sole_corners()
    pos = torch.as_tensor(body_pos[:, bodies, None, :])  # [T, 2, 1, 3]
    quat = torch.as_tensor(body_quat[:, bodies, None, :])
    return (pos + quat_apply(quat, torch.as_tensor(corners, dtype=pos.dtype))).numpy()


def center_of_mass(root_pos: np.ndarray, root_quat: np.ndarray, joint_pos: np.ndarray) -> np.ndarray:
    """Whole-body centre of mass ``[T, 3]`` (world) of the built-in G1 at each frame's root position ``[T, 3]``,
    root orientation ``[T, 4]`` (wxyz) and joint angles ``[T, 29]``."""
    model = shared_model()
    data = mujoco.MjData(model)
    com = np.empty((len(root_pos), 3))
    for t, frame in enumerate(np.concatenate([root_pos, root_quat, joint_pos], axis=1)):
        data.qpos[:] = frame
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        com[t] = data.subtree_com[0]
    return com
