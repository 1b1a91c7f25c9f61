"""Rotation and state conventions shared by every part of physiflow.

All functions take batched torch tensors with arbitrary leading dimensions ``[...]``.

* **Quaternions are wxyz** (MuJoCo's order), unit norm. Data stored as xyzw (the Unitree/LAFAN1
  CSV layout, GMR pickles, scipy) is converted at the boundary with :func:`quat_xyzw_to_wxyz`.
  :func:`matrix_to_quat` returns the representative with ``w >= 0``.
* **6D rotation** (Zhou et al., 2019): the first two *columns* of the rotation matrix,
  ``rot6d = [R[:, 0], R[:, 1]]`` i.e. ``(R00, R10, R20, R01, R11, R21)``. Decoded with Gram-Schmidt.
* **Heading (yaw) frame**: the world frame rotated about +z by the robot's yaw, the yaw being the
  angle of the root's x axis projected on the ground plane. Quantities "in the heading frame" are
  expressed relative to the root position, rotated by the inverse heading.
* **38-d robot state** of the paper: ``[root position (3), root 6D rotation (6), 29 joint angles]``
  in :data:`physiflow.robot.G1_JOINT_NAMES` order (:func:`pack_state` / :func:`unpack_state`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

ROOT_POS_DIM = 3
ROT6D_DIM = 6
NUM_JOINTS = 29
STATE_DIM = ROOT_POS_DIM + ROT6D_DIM + NUM_JOINTS

_EPS = 1e-9


def _check_last_dim(x: torch.Tensor, size: int, name: str) -> None:
    if x.shape[-1] != size:
        raise ValueError(f"{name} must have last dimension {size}, got shape {tuple(x.shape)}")


def quat_xyzw_to_wxyz(q: torch.Tensor) -> torch.Tensor:
    """Reorder quaternions ``[..., 4]`` from xyzw to wxyz."""
    _check_last_dim(q, 4, "quaternion")
    return q[..., [3, 0, 1, 2]]


def quat_wxyz_to_xyzw(q: torch.Tensor) -> torch.Tensor:
    """Reorder quaternions ``[..., 4]`` from wxyz to xyzw."""
    _check_last_dim(q, 4, "quaternion")
    return q[..., [1, 2, 3, 0]]


def quat_normalize(q: torch.Tensor) -> torch.Tensor:
    """Unit-normalise quaternions ``[..., 4]``."""
    _check_last_dim(q, 4, "quaternion")
    return q / q.norm(dim=-1, keepdim=True).clamp_min(_EPS)


def quat_conjugate(q: torch.Tensor) -> torch.Tensor:
    """Conjugate (= inverse for unit quaternions) of wxyz quaternions ``[..., 4]``."""
    _check_last_dim(q, 4, "quaternion")
    return torch.cat([q[..., :1], -q[..., 1:]], dim=-1)


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``a * b`` of wxyz quaternions ``[..., 4]`` (broadcasting)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )


def quat_apply(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate vectors ``v [..., 3]`` by unit wxyz quaternions ``q [..., 4]`` (broadcasting)."""
    _check_last_dim(q, 4, "quaternion")
    _check_last_dim(v, 3, "vector")
    batch = torch.broadcast_shapes(q.shape[:-1], v.shape[:-1])
    q, v = q.expand(*batch, 4), v.expand(*batch, 3)
    w, xyz = q[..., :1], q[..., 1:]
    t = 2.0 * torch.linalg.cross(xyz, v, dim=-1)
    return v + w * t + torch.linalg.cross(xyz, t, dim=-1)


def quat_to_axis_angle(q: torch.Tensor) -> torch.Tensor:
    """Rotation vectors ``[..., 3]`` (axis * angle, angle in [0, pi]) of wxyz quaternions ``[..., 4]``."""
    _check_last_dim(q, 4, "quaternion")
    q = torch.where(q[..., :1] < 0, -q, q)
    sin_half = q[..., 1:].norm(dim=-1, keepdim=True)
    angle = 2.0 * torch.atan2(sin_half, q[..., :1])
    # angle / sin(angle / 2) -> 2 as the angle -> 0
    scale = torch.where(sin_half > 1e-8, angle / sin_half.clamp_min(1e-12), torch.full_like(angle, 2.0))
    return q[..., 1:] * scale


def axis_angle_to_quat(v: torch.Tensor) -> torch.Tensor:
    """wxyz quaternions ``[..., 4]`` of rotation vectors ``v [..., 3]`` (axis * angle)."""
    _check_last_dim(v, 3, "rotation vector")
    angle = v.norm(dim=-1, keepdim=True)
    half = 0.5 * angle
    # sin(angle / 2) / angle -> 1 / 2 as the angle -> 0
    scale = torch.where(angle > 1e-8, torch.sin(half) / angle.clamp_min(1e-12), torch.full_like(angle, 0.5))
    return torch.cat([torch.cos(half), v * scale], dim=-1)


def quat_slerp(q0: torch.Tensor, q1: torch.Tensor, t: torch.Tensor | float) -> torch.Tensor:
    """Spherical interpolation of wxyz quaternions ``[..., 4]`` at fractions ``t [...]`` (shortest arc).

    Falls back to normalised linear interpolation below 1e-4 rad, where the two agree to ~1e-9.
    """
    t = torch.as_tensor(t, dtype=q0.dtype, device=q0.device)[..., None]
    dot = (q0 * q1).sum(-1, keepdim=True)
    q1 = torch.where(dot < 0, -q1, q1)
    dot = dot.abs().clamp(max=1.0)
    theta = torch.acos(dot)
    sin_theta = torch.sin(theta)
    small = sin_theta < 1e-4
    safe = torch.where(small, torch.ones_like(sin_theta), sin_theta)
    w0 = torch.where(small, 1.0 - t, torch.sin((1.0 - t) * theta) / safe)
    w1 = torch.where(small, t, torch.sin(t * theta) / safe)
    return quat_normalize(w0 * q0 + w1 * q1)


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``[..., 3, 3]`` of wxyz quaternions ``[..., 4]`` (normalised first)."""
    w, x, y, z = quat_normalize(q).unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]  # fmt: skip
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


def matrix_to_quat(m: torch.Tensor) -> torch.Tensor:
    """wxyz quaternions ``[..., 4]`` (``w >= 0``) of rotation matrices ``[..., 3, 3]``.

    Uses the best-conditioned of the four Shepperd candidates per element, so rotations near 180°
    are as accurate as those near identity.
    """
    if m.shape[-2:] != (3, 3):
        raise ValueError(f"rotation matrix must have shape [..., 3, 3], got {tuple(m.shape)}")
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    # Squared-magnitude estimates of 4w^2, 4x^2, 4y^2, 4z^2.
    diag = torch.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], dim=-1
    )
    candidates = torch.stack(
        [
            torch.stack([diag[..., 0], m21 - m12, m02 - m20, m10 - m01], dim=-1),
            torch.stack([m21 - m12, diag[..., 1], m10 + m01, m02 + m20], dim=-1),
            torch.stack([m02 - m20, m10 + m01, diag[..., 2], m21 + m12], dim=-1),
            torch.stack([m10 - m01, m20 + m02, m21 + m12, diag[..., 3]], dim=-1),
        ],
        dim=-2,
    )
    best = diag.argmax(dim=-1, keepdim=True)
    q = torch.gather(candidates, -2, best.unsqueeze(-1).expand(*best.shape, 4)).squeeze(-2)
    q = quat_normalize(q)
    return torch.where(q[..., :1] < 0, -q, q)


def matrix_to_rot6d(m: torch.Tensor) -> torch.Tensor:
    """6D rotations ``[..., 6]``: the first two columns of ``m [..., 3, 3]``."""
    if m.shape[-2:] != (3, 3):
        raise ValueError(f"rotation matrix must have shape [..., 3, 3], got {tuple(m.shape)}")
    return torch.cat([m[..., :, 0], m[..., :, 1]], dim=-1)


def rot6d_to_matrix(r: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``[..., 3, 3]`` from 6D rotations ``[..., 6]`` by Gram-Schmidt.

    Any 6-vector whose two halves are not parallel maps to a valid rotation (the decoder used as
    a network output head); for an exact 6D rotation it inverts :func:`matrix_to_rot6d`.
    """
    _check_last_dim(r, ROT6D_DIM, "6D rotation")
    a, b = r[..., :3], r[..., 3:]
    c0 = a / a.norm(dim=-1, keepdim=True).clamp_min(_EPS)
    b = b - (c0 * b).sum(-1, keepdim=True) * c0
    c1 = b / b.norm(dim=-1, keepdim=True).clamp_min(_EPS)
    c2 = torch.linalg.cross(c0, c1, dim=-1)
    return torch.stack([c0, c1, c2], dim=-1)


def quat_to_rot6d(q: torch.Tensor) -> torch.Tensor:
    """6D rotations ``[..., 6]`` of wxyz quaternions ``[..., 4]``."""
    return matrix_to_rot6d(quat_to_matrix(q))


def rot6d_to_quat(r: torch.Tensor) -> torch.Tensor:
    """wxyz quaternions ``[..., 4]`` (``w >= 0``) of 6D rotations ``[..., 6]``."""
    return matrix_to_quat(rot6d_to_matrix(r))


def wrap_angle(angle):
    """``angle`` (rad; a float, numpy array or tensor) wrapped into [-pi, pi)."""
    return (angle + math.pi) % (2 * math.pi) - math.pi


def quat_yaw(q: torch.Tensor) -> torch.Tensor:
    """Heading angle ``[...]`` (rad, in (-pi, pi]) of wxyz quaternions ``[..., 4]``."""
    w, x, y, z = q.unbind(-1)
    return torch.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def yaw_to_quat(yaw: torch.Tensor) -> torch.Tensor:
    """wxyz quaternions ``[..., 4]`` of rotations by ``yaw [...]`` about +z."""
    half = 0.5 * yaw
    zeros = torch.zeros_like(half)
    return torch.stack([torch.cos(half), zeros, zeros, torch.sin(half)], dim=-1)


def matrix_yaw(m: torch.Tensor) -> torch.Tensor:
    """Heading angle ``[...]`` (rad, in (-pi, pi]) of rotation matrices ``[..., 3, 3]``."""
    return torch.atan2(m[..., 1, 0], m[..., 0, 0])


def yaw_to_matrix(yaw: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``[..., 3, 3]`` about +z by ``yaw [...]``."""
    c, s, zero, one = torch.cos(yaw), torch.sin(yaw), torch.zeros_like(yaw), torch.ones_like(yaw)
    return torch.stack([c, -s, zero, s, c, zero, zero, zero, one], dim=-1).reshape(*yaw.shape, 3, 3)


def heading_quat(q: torch.Tensor) -> torch.Tensor:
    """The heading (yaw-only) part ``[..., 4]`` of wxyz quaternions ``[..., 4]``."""
    return yaw_to_quat(quat_yaw(q))


def world_to_heading(
    vectors: torch.Tensor, root_quat: torch.Tensor, root_pos: torch.Tensor | None = None
) -> torch.Tensor:
    """Express world vectors ``[..., 3]`` in the heading frame of ``root_quat [..., 4]``.

    With ``root_pos [..., 3]`` the vectors are points and are taken relative to the root first;
    without, they are free vectors (velocities, offsets). ``vectors`` may carry extra dimensions
    before the last (e.g. ``[..., n_bodies, 3]``) when ``root_quat`` is unsqueezed to broadcast.
    """
    if root_pos is not None:
        vectors = vectors - root_pos
    return quat_apply(quat_conjugate(heading_quat(root_quat)), vectors)


class RobotState(NamedTuple):
    """Unpacked 38-d robot state: root position ``[..., 3]``, root wxyz quaternion ``[..., 4]``,
    joint angles ``[..., 29]``."""

    root_pos: torch.Tensor
    root_quat: torch.Tensor
    joint_pos: torch.Tensor


def pack_state(root_pos: torch.Tensor, root_quat: torch.Tensor, joint_pos: torch.Tensor) -> torch.Tensor:
    """Pack the 38-d state ``[..., 38]`` from root position, wxyz quaternion and 29 joint angles."""
    _check_last_dim(root_pos, ROOT_POS_DIM, "root_pos")
    _check_last_dim(root_quat, 4, "root_quat")
    _check_last_dim(joint_pos, NUM_JOINTS, "joint_pos")
    return torch.cat([root_pos, quat_to_rot6d(root_quat), joint_pos], dim=-1)


def unpack_state(state: torch.Tensor) -> RobotState:
    """Split a 38-d state ``[..., 38]`` into a :class:`RobotState` (quaternion decoded, ``w >= 0``)."""
    _check_last_dim(state, STATE_DIM, "state")
    root_pos, rot6d, joint_pos = state.split([ROOT_POS_DIM, ROT6D_DIM, NUM_JOINTS], dim=-1)
    return RobotState(root_pos, rot6d_to_quat(rot6d), joint_pos)
