"""From 10 Hz motion chunks to a 50 Hz reference stream.

A generator produces, at 10 Hz, a chunk of ``H = 10`` frames at 50 Hz in the heading frame of the state it
was conditioned on (a strided generator: ``H`` tokens ``stride`` frames apart, :func:`interpolate_tokens` fills
in the 50 Hz frames between them). :func:`heading_to_world` places a chunk in the world; the hierarchy
(:class:`~physiflow.modules.hierarchy.HierarchicalPolicy`) executes the first ``execute = 5`` frames of each
chunk (the next chunk arrives after 5 frames), optionally fusing the overlapping frames of the previous chunk
into the new one with linearly decaying weights (:func:`fuse_chunks`).
"""

from __future__ import annotations

import torch

from physiflow.robot.conventions import (
    matrix_to_rot6d,
    quat_apply,
    quat_yaw,
    rot6d_to_matrix,
    rot6d_to_quat,
    wrap_angle,
    yaw_to_matrix,
    yaw_to_quat,
)


def world_to_heading_state(state_world: torch.Tensor) -> torch.Tensor:
    """A world 38-d state ``[B, 38]`` in its own heading frame: ``(0, 0, z)``, tilt-only 6D, joints."""
    yaw = quat_yaw(rot6d_to_quat(state_world[:, 3:9]))
    relative = yaw_to_matrix(-yaw) @ rot6d_to_matrix(state_world[:, 3:9])
    zeros = torch.zeros_like(state_world[:, :2])
    return torch.cat([zeros, state_world[:, 2:3], matrix_to_rot6d(relative), state_world[:, 9:]], dim=-1)


def world_to_frame(frames: torch.Tensor, anchor_world: torch.Tensor) -> torch.Tensor:
    """World states ``[B, K, 38]`` in the heading frame of ``anchor_world [B, 38]`` (inverse of
    :func:`heading_to_world`: xy relative to the anchor and turned by its yaw, z absolute)."""
    yaw = quat_yaw(rot6d_to_quat(anchor_world[:, 3:9]))
    inverse = yaw_to_quat(-yaw)[:, None, :].expand(*frames.shape[:2], 4)
    offset = frames[..., :3] - torch.cat([anchor_world[:, None, :2], torch.zeros_like(anchor_world[:, None, :1])], -1)
    xy = quat_apply(inverse, offset * torch.tensor([1.0, 1.0, 0.0], dtype=frames.dtype, device=frames.device))
    position = torch.cat([xy[..., :2], frames[..., 2:3]], dim=-1)
    rotation = yaw_to_matrix(-yaw)[:, None] @ rot6d_to_matrix(frames[..., 3:9])
    return torch.cat([position, matrix_to_rot6d(rotation), frames[..., 9:]], dim=-1)


def frames_before(states_world: torch.Tensor, frames: torch.Tensor, count: int) -> torch.Tensor:
    """``[n, count, 38]``: the ``count`` states of ``states_world [T, 38]`` (one motion at 50 Hz) before each of
    ``frames [n]`` (indices), newest first, in the heading frame of the state at that frame; the motion's first
    state stands in for those before its start (the robot at rest). A motion-context generator's ``previous``."""
    if count < 1:
        raise ValueError(f"frames_before: count must be >= 1, got {count}")
    back = (frames[:, None] - torch.arange(1, count + 1, device=frames.device)[None]).clamp_min(0)  # [n, count]
    return world_to_frame(states_world[back], states_world[frames])


def frames_after(states_world: torch.Tensor, frames: torch.Tensor, count: int, *,
                 stride: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """``(future [n, count, 38], valid [n, count])``: the states of ``states_world [T, 38]`` (one motion at 50 Hz)
    ``stride, 2 * stride, ..., count * stride`` frames after each of ``frames [n]`` (indices), in the heading
    frame of the state at that frame; past the motion's end zero and not ``valid`` (nothing padded silently).
    With ``stride = 1`` the ``future_windows`` the VLA dataset records; a strided generator's targets
    (:attr:`~physiflow.modules.flow.MotionGeneratorConfig.frame_stride`)."""
    if count < 1 or stride < 1:
        raise ValueError(f"frames_after: count and stride must be >= 1, got {count} and {stride}")
    ahead = frames[:, None] + stride * torch.arange(1, count + 1, device=frames.device)[None]  # [n, count]
    valid = ahead < states_world.shape[0]
    future = world_to_frame(states_world[ahead.clamp_max(states_world.shape[0] - 1)], states_world[frames])
    return torch.where(valid[..., None], future, torch.zeros_like(future)), valid


def interpolate_tokens(tokens: torch.Tensor, state: torch.Tensor, stride: int) -> torch.Tensor:
    """A strided generator's motion tokens ``[B, H, 38]`` (frames ``stride`` apart after ``state [B, 38]``, both
    in one frame) -> the 50 Hz chunk ``[B, H * stride, 38]``: every frame between two tokens (and between the
    state and the first token) linearly interpolated, the 6D rotations re-orthonormalised. ``stride = 1``
    returns ``tokens``."""
    if stride < 1:
        raise ValueError(f"interpolate_tokens: stride must be >= 1, got {stride}")
    if stride == 1:
        return tokens
    knots = torch.cat([state[:, None], tokens], dim=1)  # [B, H + 1, 38]
    weight = torch.arange(1, stride + 1, dtype=tokens.dtype, device=tokens.device)[:, None] / stride  # [stride, 1]
    frames = knots[:, :-1, None] + weight * (knots[:, 1:, None] - knots[:, :-1, None])  # [B, H, stride, 38]
    frames = frames.reshape(tokens.shape[0], -1, tokens.shape[-1])
    rotation = matrix_to_rot6d(rot6d_to_matrix(frames[..., 3:9]))
    return torch.cat([frames[..., :3], rotation, frames[..., 9:]], dim=-1)


ODOMETRY_DIM = 4


def odometry(states_world: torch.Tensor, times_s: torch.Tensor) -> torch.Tensor:
    """What the robot knows of its own progress since its first state (where the instruction was given):
    ``[T, 4]`` = the xy of each of ``states_world [T, 38]`` in the first state's heading frame (m), its heading
    change unwrapped along the sequence (rad; consecutive states must be less than pi apart), and the time since
    the first state (``times_s [T]``, s)."""
    if states_world.dim() != 2 or states_world.shape[0] < 1 or times_s.shape != states_world.shape[:1]:
        raise ValueError(f"odometry: expected states [T, 38] (T >= 1) and times [T], got "
                         f"{tuple(states_world.shape)} and {tuple(times_s.shape)}")
    start = states_world[:1]
    xy = world_to_frame(states_world[None], start)[0, :, :2]
    yaw = quat_yaw(rot6d_to_quat(states_world[:, 3:9]))
    turned = torch.cat([yaw.new_zeros(1), wrap_angle(yaw.diff())]).cumsum(0)
    return torch.cat([xy, turned[:, None], (times_s - times_s[0])[:, None].to(xy.dtype)], dim=-1)


def odometry_step(origin_world: torch.Tensor, turned: torch.Tensor, state_world: torch.Tensor,
                  elapsed_s: torch.Tensor) -> torch.Tensor:
    """:func:`odometry` one state at a time: ``[B, 4]`` for ``state_world [B, 38]`` since ``origin_world [B, 38]``
    (the first state), from the heading ``turned [B]`` (rad, unwrapped) at the previous state, which must be less
    than pi from this one, and the time since the origin ``elapsed_s [B]`` (s)."""
    batch = origin_world.shape[:1]
    if origin_world.dim() != 2 or state_world.shape != origin_world.shape or not (
            turned.shape == elapsed_s.shape == batch):
        raise ValueError(f"odometry_step: expected origin and state [B, 38], turned and elapsed [B], got "
                         f"{tuple(origin_world.shape)}, {tuple(state_world.shape)}, {tuple(turned.shape)} and "
                         f"{tuple(elapsed_s.shape)}")
    xy = world_to_frame(state_world[:, None], origin_world)[:, 0, :2]
    yaw, start = (quat_yaw(rot6d_to_quat(s[:, 3:9])) for s in (state_world, origin_world))
    turned = turned.to(xy.dtype)
    turned = turned + wrap_angle(yaw - start - turned)
    return torch.cat([xy, turned[:, None], elapsed_s[:, None].to(xy.dtype)], dim=-1)


def fuse_chunks(leftover: torch.Tensor, chunk: torch.Tensor, fuse: float) -> torch.Tensor:
    """Blend the previous chunk's not-yet-executed frames ``leftover [B, L, 38]`` into the first frames of
    ``chunk [B, H, 38]``; the old frames' weight falls linearly from ``fuse`` to 0 over the overlap."""
    overlap = min(leftover.shape[1], chunk.shape[1])
    if fuse <= 0 or overlap == 0:
        return chunk
    weights = fuse * torch.linspace(1.0, 0.0, overlap + 1, dtype=chunk.dtype, device=chunk.device)[:-1]
    weights = weights[None, :, None]
    fused = chunk.clone()
    fused[:, :overlap] = weights * leftover[:, :overlap] + (1 - weights) * chunk[:, :overlap]
    return fused


def heading_to_world(chunk: torch.Tensor, anchor_world: torch.Tensor) -> torch.Tensor:
    """Chunk ``[B, H, 38]`` in the heading frame of ``anchor_world [B, 38]`` -> world states ``[B, H, 38]``."""
    yaw = quat_yaw(rot6d_to_quat(anchor_world[:, 3:9]))
    heading = yaw_to_quat(yaw)[:, None, :].expand(*chunk.shape[:2], 4)
    xy = quat_apply(heading, chunk[..., :3] * torch.tensor([1.0, 1.0, 0.0], dtype=chunk.dtype, device=chunk.device))
    position = torch.cat([xy[..., :2] + anchor_world[:, None, :2], chunk[..., 2:3]], dim=-1)
    rotation = yaw_to_matrix(yaw)[:, None] @ rot6d_to_matrix(chunk[..., 3:9])
    return torch.cat([position, matrix_to_rot6d(rotation), chunk[..., 9:]], dim=-1)
