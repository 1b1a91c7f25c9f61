"""Property tests for the rotation conventions (round trips, batched shapes, near-singular cases)."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from physiflow.robot import (
    STATE_DIM,
    heading_quat,
    matrix_to_quat,
    matrix_to_rot6d,
    pack_state,
    quat_apply,
    quat_conjugate,
    quat_mul,
    quat_to_matrix,
    quat_to_rot6d,
    quat_wxyz_to_xyzw,
    quat_xyzw_to_wxyz,
    quat_yaw,
    rot6d_to_matrix,
    rot6d_to_quat,
    unpack_state,
    world_to_heading,
    yaw_to_quat,
)

finite = st.floats(-1.0, 1.0, allow_nan=False, width=64)
batch_shapes = st.lists(st.integers(1, 4), min_size=0, max_size=3).map(tuple)


def _unit_quats(shape, values):
    q = torch.as_tensor(values, dtype=torch.float64).reshape(*shape, 4)
    return q / q.norm(dim=-1, keepdim=True)


@st.composite
def quaternions(draw):
    shape = draw(batch_shapes)
    n = int(np.prod(shape, dtype=int)) * 4
    values = draw(arrays(np.float64, n, elements=finite).filter(lambda a: np.all(
        np.linalg.norm(a.reshape(-1, 4), axis=-1) > 0.1)))
    return _unit_quats(shape, values)


def _same_rotation(q1, q2, atol=1e-9):
    # q and -q are the same rotation
    dot = (q1 * q2).sum(-1).abs()
    torch.testing.assert_close(dot, torch.ones_like(dot), atol=atol, rtol=0)


@settings(max_examples=200, deadline=None)
@given(quaternions())
def test_quat_matrix_round_trip(q):
    m = quat_to_matrix(q)
    assert m.shape == (*q.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=q.dtype).expand_as(m)
    torch.testing.assert_close(m @ m.transpose(-1, -2), eye, atol=1e-12, rtol=0)
    back = matrix_to_quat(m)
    assert back.shape == q.shape
    assert torch.all(back[..., 0] >= 0)
    _same_rotation(back, q)


@settings(max_examples=200, deadline=None)
@given(quaternions())
def test_rot6d_round_trips(q):
    r6 = quat_to_rot6d(q)
    assert r6.shape == (*q.shape[:-1], 6)
    _same_rotation(rot6d_to_quat(r6), q)
    m = quat_to_matrix(q)
    torch.testing.assert_close(rot6d_to_matrix(matrix_to_rot6d(m)), m, atol=1e-12, rtol=0)


@settings(max_examples=100, deadline=None)
@given(quaternions(), st.floats(1e-6, 0.3))
def test_rot6d_decoder_orthonormalises_perturbed_inputs(q, noise):
    r6 = quat_to_rot6d(q)
    perturbed = r6 + noise * torch.sin(torch.arange(6, dtype=r6.dtype) + r6.sum(-1, keepdim=True))
    m = rot6d_to_matrix(perturbed)
    eye = torch.eye(3, dtype=q.dtype).expand_as(m)
    torch.testing.assert_close(m @ m.transpose(-1, -2), eye, atol=1e-9, rtol=0)
    torch.testing.assert_close(torch.linalg.det(m), torch.ones(m.shape[:-2], dtype=m.dtype), atol=1e-9, rtol=0)


@pytest.mark.parametrize("angle", [math.pi, math.pi - 1e-7, math.pi + 1e-9, 1e-9, 0.0])
@given(axis=arrays(np.float64, 3, elements=finite).filter(lambda a: np.linalg.norm(a) > 0.1))
@settings(max_examples=50, deadline=None)
def test_near_singular_rotations(angle, axis):
    axis = torch.as_tensor(axis / np.linalg.norm(axis))
    q = torch.cat([torch.tensor([math.cos(angle / 2)], dtype=torch.float64), math.sin(angle / 2) * axis])
    _same_rotation(matrix_to_quat(quat_to_matrix(q)), q, atol=1e-9)
    _same_rotation(rot6d_to_quat(quat_to_rot6d(q)), q, atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(quaternions())
def test_xyzw_wxyz_round_trip_and_order(q):
    xyzw = quat_wxyz_to_xyzw(q)
    torch.testing.assert_close(xyzw[..., 3], q[..., 0])
    torch.testing.assert_close(quat_xyzw_to_wxyz(xyzw), q)


@settings(max_examples=100, deadline=None)
@given(quaternions(), quaternions())
def test_quat_mul_matches_matrix_product_and_apply(a, b):
    a, b = torch.broadcast_tensors(a.reshape(-1, 4)[:1], b.reshape(-1, 4))
    torch.testing.assert_close(quat_to_matrix(quat_mul(a, b)), quat_to_matrix(a) @ quat_to_matrix(b),
                               atol=1e-12, rtol=0)
    v = torch.tensor([0.3, -1.2, 2.0], dtype=a.dtype).expand(*a.shape[:-1], 3)
    torch.testing.assert_close(quat_apply(a, v), (quat_to_matrix(a) @ v.unsqueeze(-1)).squeeze(-1),
                               atol=1e-12, rtol=0)
    torch.testing.assert_close(quat_apply(quat_conjugate(a), quat_apply(a, v)), v, atol=1e-12, rtol=0)


@settings(max_examples=100, deadline=None)
@given(quaternions())
def test_heading_is_yaw_only_and_leaves_a_tilt(q):
    h = heading_quat(q)
    torch.testing.assert_close(h[..., 1:3], torch.zeros_like(h[..., 1:3]))
    torch.testing.assert_close(quat_yaw(yaw_to_quat(quat_yaw(q))), quat_yaw(q), atol=1e-9, rtol=0)
    # In the heading frame the root's x axis has no lateral (y) component.
    x_axis = quat_apply(q, torch.tensor([1.0, 0.0, 0.0], dtype=q.dtype).expand(*q.shape[:-1], 3))
    local = world_to_heading(x_axis, q)
    torch.testing.assert_close(local[..., 1], torch.zeros_like(local[..., 1]), atol=1e-9, rtol=0)
    assert torch.all(local[..., 0] >= -1e-9)


def test_world_to_heading_points_are_root_relative():
    q = yaw_to_quat(torch.tensor([math.pi / 2]))
    p = world_to_heading(torch.tensor([[1.0, 3.0, 0.5]]), q, root_pos=torch.tensor([[1.0, 1.0, 0.0]]))
    torch.testing.assert_close(p, torch.tensor([[2.0, 0.0, 0.5]]), atol=1e-6, rtol=0)


@settings(max_examples=100, deadline=None)
@given(quaternions())
def test_state_pack_unpack_round_trip(q):
    shape = q.shape[:-1]
    root = torch.linspace(-1, 1, 3, dtype=q.dtype).expand(*shape, 3)
    joints = torch.linspace(-2, 2, 29, dtype=q.dtype).expand(*shape, 29)
    state = pack_state(root, q, joints)
    assert state.shape == (*shape, STATE_DIM)
    out = unpack_state(state)
    torch.testing.assert_close(out.root_pos, root)
    torch.testing.assert_close(out.joint_pos, joints)
    _same_rotation(out.root_quat, q)


def test_bad_shapes_are_named():
    with pytest.raises(ValueError, match="state must have last dimension 38"):
        unpack_state(torch.zeros(2, 37))
    with pytest.raises(ValueError, match="joint_pos must have last dimension 29"):
        pack_state(torch.zeros(3), torch.tensor([1.0, 0, 0, 0]), torch.zeros(28))
    with pytest.raises(ValueError, match=r"rotation matrix must have shape \[..., 3, 3\]"):
        matrix_to_quat(torch.zeros(3, 4))
