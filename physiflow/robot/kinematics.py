"""Forward kinematics of the G1: exact (MuJoCo) over many frames, and batched differentiable (torch).

Both return, for each of the 30 bodies of :data:`~physiflow.robot.G1_BODY_NAMES`, the world position
and wxyz orientation of the body frame.
"""

from __future__ import annotations

import mujoco
import numpy as np
import torch
from torch import nn

from physiflow.robot.conventions import axis_angle_to_quat, quat_apply, quat_mul
from physiflow.robot.g1 import G1_BODY_NAMES, G1_JOINT_NAMES, load_g1_model


def mujoco_forward_kinematics(model: mujoco.MjModel, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Body positions ``[T, 30, 3]`` and wxyz orientations ``[T, 30, 4]`` for ``qpos [T, 36]`` (mj_kinematics)."""
    qpos = np.asarray(qpos, dtype=np.float64)
    if qpos.ndim != 2 or qpos.shape[1] != model.nq:
        raise ValueError(f"qpos must have shape [T, {model.nq}], got {qpos.shape}")
    data = mujoco.MjData(model)
    ids = np.array([model.body(b).id for b in G1_BODY_NAMES])
    pos = np.empty((len(qpos), len(ids), 3))
    quat = np.empty((len(qpos), len(ids), 4))
    for t, q in enumerate(qpos):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        pos[t] = data.xpos[ids]
        quat[t] = data.xquat[ids]
    return pos, quat


class TorchForwardKinematics(nn.Module):
    """Batched, differentiable forward kinematics of a G1 model's kinematic tree (any device).

    ``forward(root_pos [..., 3], root_quat [..., 4], joint_pos [..., 29])`` returns
    ``(body_pos [..., 30, 3], body_quat [..., 30, 4])`` in world coordinates, bodies in
    :data:`G1_BODY_NAMES` order. Matches MuJoCo's ``mj_kinematics`` to float precision.
    """

    def __init__(self, model: mujoco.MjModel | None = None):
        super().__init__()
        model = load_g1_model() if model is None else model
        body_ids = [model.body(b).id for b in G1_BODY_NAMES]
        index = {bid: i for i, bid in enumerate(body_ids)}
        parents, joints, axes = [], [], []
        for bid in body_ids[1:]:
            parents.append(index[model.body_parentid[bid]])
            jid = model.body_jntadr[bid]
            if model.body_jntnum[bid] != 1 or np.any(model.jnt_pos[jid] != 0):
                raise ValueError(f"body {model.body(bid).name}: expected one hinge joint at the body origin")
            joints.append(G1_JOINT_NAMES.index(model.joint(jid).name))
            axes.append(model.jnt_axis[jid])
        self.parents = parents
        self.joints = joints
        self.register_buffer("offsets", torch.as_tensor(model.body_pos[body_ids[1:]], dtype=torch.float64))
        self.register_buffer("rest_quats", torch.as_tensor(model.body_quat[body_ids[1:]], dtype=torch.float64))
        self.register_buffer("axes", torch.as_tensor(np.array(axes), dtype=torch.float64))

    def forward(
        self, root_pos: torch.Tensor, root_quat: torch.Tensor, joint_pos: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        dtype = joint_pos.dtype
        offsets, rest, axes = self.offsets.to(dtype), self.rest_quats.to(dtype), self.axes.to(dtype)
        joint_rot = axis_angle_to_quat(axes * joint_pos[..., self.joints, None])  # [..., 29, 4]
        local_quat = quat_mul(rest.expand_as(joint_rot), joint_rot)
        positions, quats = [root_pos], [root_quat]
        for i, parent in enumerate(self.parents):
            parent_pos, parent_quat = positions[parent], quats[parent]
            positions.append(parent_pos + quat_apply(parent_quat, offsets[i].expand_as(parent_pos)))
            quats.append(quat_mul(parent_quat, local_quat[..., i, :]))
        return torch.stack(positions, dim=-2), torch.stack(quats, dim=-2)
