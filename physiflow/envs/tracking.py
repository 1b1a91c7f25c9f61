"""Motion-tracking task (stage 1, the "Cerebellar brain"'s training ground), computed for a batch at once.

Each episode draws a clip and a start phase from a :class:`~physiflow.motion.MotionLibrary` (adaptive:
phases where the policy failed are drawn more often), initialises the robot on the reference state
(RSI), and rewards tracking with named terms (:data:`REWARD_TERMS`, weighted by :class:`TrackingRewards`).

:class:`TrackingBatch` is the task for N envs as ``[N, ...]`` torch tensors: reference lookup, RSI,
observations, reward terms, terminations and truncations, from the state of a
:class:`~physiflow.envs.batch.PhysicsBatch`. The batched TorchRL env (:class:`~physiflow.envs.TrackingEnv`)
runs it for its N envs; the dm_control :class:`TrackingTask` runs it as a batch of one.

Observations:

* ``student`` — deployable: proprioception history (``history`` x 93: gyro, gravity in the pelvis frame,
  joint positions, joint velocities, last action) + the current reference frame (41: joint positions,
  root linear velocity in the reference heading frame, root angular velocity in the reference root frame,
  root height, gravity in the reference root frame, sin/cos of the reference yaw relative to the robot's),
  then the anchor error (``anchor_observation``): where the reference's anchor body (the torso) is relative
  to the robot's, in the robot's anchor frame — position (3, "pose" only) and the relative rotation's first
  two columns (6). The anchor error is part of the reference input: it is what lets the student correct
  drift. Observation noise adds ``25x`` / ``5x`` the noise level to it.
* ``teacher`` — privileged: the student's vector + root linear velocity in the pelvis frame (3), pelvis
  height (1), key-body position errors in the robot's heading frame (14 x 3), ``future_steps`` reference
  frames (each: joint positions 29, root position relative to the robot 3, root 6D rotation relative to
  the robot's heading 6) and the randomised physical parameters (13).
* ``reference_joint_pos`` — the current reference joints (what residual actions are added to).
* ``metrics`` — ``joint_error_rad`` (mean |q - q_ref|), ``body_pos_error_m`` (mean key-body error,
  root-relative in the heading frame), ``body_pos_error_world_m``, ``anchor_pos_error_m`` (the anchor's
  global position error), ``anchor_ori_error_rad`` (its global orientation error), ``heading_error_rad``
  (the pelvis's heading against the reference's).

Episodes start on the reference state at a random phase, perturbed by ``start_noise``, and run
``hold_seconds`` past the clip's end on its last frame held still (the scenes hold 2 s after a motion).
* ``reward_terms`` — each term of the reward (they sum to it), by :class:`TrackingRewards` field name.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import torch
from dm_env import specs

from physiflow.envs.base import G1Task
from physiflow.envs.batch import ControlBatch
from physiflow.envs.config import NUM_JOINTS, PROPRIO_DIM, ControlConfig, joint_action_scale
from physiflow.envs.contacts import check_physics_presets
from physiflow.envs.physics import G1Physics
from physiflow.envs.randomization import privileged_vector
from physiflow.envs.scene_layout import place_seat
from physiflow.motion.clip import MotionClip
from physiflow.motion.library import MotionLibrary
from physiflow.robot.conventions import (
    axis_angle_to_quat,
    matrix_to_quat,
    matrix_yaw,
    quat_mul,
    quat_to_axis_angle,
    quat_to_matrix,
    rot6d_to_matrix,
    yaw_to_matrix,
)
from physiflow.robot.g1 import G1_BODY_NAMES

KEY_BODIES: tuple[str, ...] = (
    "pelvis", "left_hip_roll_link", "left_knee_link", "left_ankle_roll_link", "right_hip_roll_link",
    "right_knee_link", "right_ankle_roll_link", "torso_link", "left_shoulder_roll_link", "left_elbow_link",
    "left_wrist_yaw_link", "right_shoulder_roll_link", "right_elbow_link", "right_wrist_yaw_link",
)  # fmt: skip
KEY_INDEX = np.array([G1_BODY_NAMES.index(b) for b in KEY_BODIES])
FEET = np.array([KEY_BODIES.index("left_ankle_roll_link"), KEY_BODIES.index("right_ankle_roll_link")])
REFERENCE_DIM = NUM_JOINTS + 3 + 3 + 1 + 3 + 2  # without the anchor error
REFERENCE_FEATURES = REFERENCE_DIM - 2  # the part stored per frame (the relative yaw's sin/cos is per step)
ANCHOR = KEY_BODIES.index("torso_link")  # the anchor body, among the key bodies
ANCHOR_DIMS = {"pose": 9, "orientation": 6, "none": 0}  # anchor error in the student input, per mode
END_EFFECTORS = np.array([KEY_BODIES.index(b) for b in ("left_ankle_roll_link", "right_ankle_roll_link",
                                                         "left_wrist_yaw_link", "right_wrist_yaw_link")])
FUTURE_FRAME_DIM = NUM_JOINTS + 3 + 6
FUTURE_RECORD_DIM = NUM_JOINTS + 3 + 9  # a future frame as stored: joints, root position, root rotation matrix
_RECORD = {"joints": slice(0, 29), "lin_vel": slice(29, 32), "ang_vel": slice(32, 35), "height": 35,
           "gravity": slice(36, 39), "features": slice(0, 39), "yaw": 39, "body_local": slice(40, 82),
           "body": slice(82, 124), "anchor_rotation": slice(124, 133)}  # fmt: skip  # columns of ReferenceTrack.record
PRIVILEGED_PARAMS_DIM = 13
METRICS = ("joint_error_rad", "body_pos_error_m", "body_pos_error_world_m", "anchor_pos_error_m",
           "anchor_ori_error_rad", "heading_error_rad")


@dataclass(frozen=True)
class TrackingRewards:
    """Weights of the reward terms (:data:`REWARD_TERMS`, one per field). A ``(weight, width)`` pair is a
    kernel ``weight * exp(-error^2 / width^2)``; a single number weighs a penalty (subtracted)."""

    joint_pos: tuple[float, float] = (0.5, 0.3)  # (weight, RMS joint error width, rad)
    body_pos: tuple[float, float] = (1.0, 0.1)  # root-relative key-body RMS error (m)
    root_height: tuple[float, float] = (0.5, 0.05)  # m
    root_orientation: tuple[float, float] = (0.5, 0.3)  # angle between gravity directions (rad)
    root_yaw: tuple[float, float] = (0.5, 0.4)  # wrapped heading error (rad); the terms above are yaw-blind
    root_lin_vel: tuple[float, float] = (0.5, 0.5)  # heading-frame velocity error (m/s)
    root_ang_vel: tuple[float, float] = (0.25, 1.5)  # rad/s
    anchor_pos: tuple[float, float] = (0.5, 0.3)  # global anchor (torso) position error (m), as BeyondMimic
    anchor_ori: tuple[float, float] = (0.5, 0.4)  # global anchor orientation error (rad)
    action_rate: float = 0.02  # penalty on |a_t - a_{t-1}|^2
    joint_limit: float = 1.0  # penalty on the excursion beyond 95 % of a joint range (rad)
    foot_slip: float = 0.1  # penalty on |v_xy|^2 of a foot on the ground (m/s)


@dataclass(frozen=True)
class StartNoise:
    """Half-widths of the uniform perturbation of an episode's start state around the reference (RSI)."""

    position: tuple[float, float, float] = (0.0, 0.0, 0.0)  # root x, y, z (m)
    orientation: tuple[float, float, float] = (0.0, 0.0, 0.0)  # root roll, pitch, yaw (rad)
    linear_velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m/s
    angular_velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)  # rad/s
    joints: float = 0.0  # joint positions (rad), kept inside the joint ranges


BEYONDMIMIC_START_NOISE = StartNoise(position=(0.05, 0.05, 0.01), orientation=(0.1, 0.1, 0.2),
                                     linear_velocity=(0.5, 0.5, 0.2), angular_velocity=(0.52, 0.52, 0.78),
                                     joints=0.1)  # fmt: skip
"""BeyondMimic's and mjlab's start-state randomisation."""


@dataclass(frozen=True)
class PelvisAssist:
    """Gains of an assistive wrench on the pelvis toward the reference's pelvis, on clips with a seat only (the
    transfers onto and off it): a training aid in the manner of assistive-force curricula. A spring-damper on the
    position and one on the orientation (axis-angle), each saturated at its maximum norm; :class:`TrackingEnv`
    applies it times its ``assist_scale``, which is 0 unless a trainer sets it (never at deployment)."""

    stiffness: float = 600.0  # N/m on the pelvis position error
    damping: float = 60.0  # N s/m on its velocity error
    rotational_stiffness: float = 80.0  # N m/rad on the pelvis orientation error
    rotational_damping: float = 8.0  # N m s/rad on its angular velocity error
    max_force: float = 200.0  # N
    max_torque: float = 60.0  # N m

    def __post_init__(self):
        for f in dataclasses.fields(self):
            if not getattr(self, f.name) >= 0:
                raise ValueError(f"PelvisAssist.{f.name} must be >= 0, got {getattr(self, f.name)!r}")


def _saturated(v: torch.Tensor, limit: float) -> torch.Tensor:
    """``v [N, 3]`` scaled down where its norm exceeds ``limit``."""
    return v * (limit / v.norm(dim=1, keepdim=True).clamp_min(limit))


@dataclass(frozen=True)
class TrackingConfig(ControlConfig):
    """Tracking task configuration (see the module docstring for observations)."""

    action_mode: str = "residual"  # "residual": target = reference + scale * action; "absolute": target = action
    action_scale: float = 0.25  # the residual per unit of action (rad) with action_scaling="uniform"
    action_scaling: str = "uniform"  # "uniform" (action_scale) or "torque" (per joint, see joint_action_scale)
    max_residual: float = 1.0  # the largest target offset from the reference (rad) a "uniform" action may ask for
    future_steps: tuple[int, ...] = (1, 2, 5, 10, 25)  # reference frames ahead (control steps) for the teacher
    random_start: bool = True  # reference-state initialisation at a random phase (else at the clip start)
    adaptive_sampling: bool = True
    max_height_error: float = 0.25  # terminate when |root height - reference| exceeds this (m)
    max_tilt_error: float = 1.0  # ... or the pelvis tilts this far (rad) from the reference's
    max_end_effector_height_error: float = 0.25  # ... or an ankle or wrist is this far (m) above/below its target
    max_anchor_drift: float = math.inf  # ... or the anchor (torso) is this far (m, horizontal) from the reference's
    contacts: str = "full"  # which geoms collide (physiflow.envs.contacts.CONTACT_PRESETS): "full" or "pairs"
    solver: str = "exact"  # the constraint solver's effort (physiflow.envs.contacts.SOLVER_PRESETS): "exact", "fast"
    anchor_observation: str = "pose"  # anchor error in the student input: "pose", "orientation" (no state
    # estimation: no anchor position) or "none" (the layout before anchors)
    hold_seconds: float = 0.0  # the episode runs this long past the clip's end, on its last frame held still
    start_noise: StartNoise = field(default_factory=StartNoise)
    rewards: TrackingRewards = field(default_factory=TrackingRewards)
    assist: PelvisAssist = field(default_factory=PelvisAssist)  # its gains; applied only at TrackingEnv.assist_scale

    def __post_init__(self):
        super().__post_init__()
        if self.action_mode not in ("residual", "absolute"):
            raise ValueError(f"action_mode must be 'residual' or 'absolute', got {self.action_mode!r}")
        joint_action_scale(action_scaling=self.action_scaling, action_scale=self.action_scale,
                           pd_gains=self.pd_gains)  # validates the scaling
        check_physics_presets(contacts=self.contacts, solver=self.solver)
        if self.anchor_observation not in ANCHOR_DIMS:
            raise ValueError(f"anchor_observation must be one of {list(ANCHOR_DIMS)}, got {self.anchor_observation!r}")
        if not self.hold_seconds >= 0:
            raise ValueError(f"hold_seconds must be >= 0, got {self.hold_seconds!r}")


# ----------------------------------------------------------------------------- reference motion
@dataclass
class ReferenceTrack:
    """One clip resampled to the control rate, with what the task reads every step (numpy)."""

    qpos: np.ndarray  # [T, 36]
    qvel: np.ndarray  # [T, 35] root linear velocity (world), root angular velocity (root frame), joints
    future: np.ndarray  # [T, 29 + 3 + 9] joints, root position and root rotation (flattened), for future frames
    record: np.ndarray  # [T, 133] what one step reads (columns: _RECORD): features, yaw, body_pos_local, body_pos,
    # anchor rotation

    @classmethod
    def of(cls, clip: MotionClip, fps: float, *, hold_frames: int = 0) -> ReferenceTrack:
        """``clip`` at ``fps``, followed by ``hold_frames`` copies of its last frame at rest."""
        clip = clip if abs(clip.fps - fps) < 1e-9 else clip.resample(fps)
        rot = quat_to_matrix(torch.tensor(clip.root_quat)).numpy()  # [T, 3, 3]
        anchor = quat_to_matrix(torch.tensor(clip.body_quat[:, KEY_INDEX[ANCHOR]])).numpy()
        ang_local = np.einsum("tji,tj->ti", rot, clip.root_ang_vel)
        # the yaw-independent part of the student's reference, by the function the deployed controller and stage 4
        # use (velocities by backward differences), so that a tracker sees the same features everywhere
        states = torch.as_tensor(clip.state)
        features = reference_features(states[:1], states[None], dt=1.0 / fps)[0, :, :REFERENCE_FEATURES].numpy()
        record = np.concatenate([features, clip.heading[:, None], clip.body_pos_heading[:, KEY_INDEX].reshape(-1, 42),
                                 clip.body_pos[:, KEY_INDEX].reshape(-1, 42), anchor.reshape(-1, 9)], axis=1)
        future = np.concatenate([clip.qpos[:, 7:], clip.qpos[:, :3], rot.reshape(-1, 9)], axis=1)
        qvel = np.concatenate([clip.root_lin_vel, ang_local, clip.joint_vel], axis=1)
        track = cls(qpos=clip.qpos, qvel=qvel, future=future, record=record)
        return track.held(hold_frames) if hold_frames else track

    def held(self, frames: int) -> ReferenceTrack:
        """This track followed by ``frames`` copies of its last frame with every velocity zero."""
        record = np.repeat(self.record[-1:], frames, axis=0)
        record[:, _RECORD["lin_vel"]] = record[:, _RECORD["ang_vel"]] = 0.0

        def extend(x, last):
            return np.concatenate([x, np.repeat(last, frames, axis=0)])

        return ReferenceTrack(qpos=extend(self.qpos, self.qpos[-1:]), qvel=extend(self.qvel, 0 * self.qvel[-1:]),
                              future=extend(self.future, self.future[-1:]),
                              record=np.concatenate([self.record, record]))

    def __len__(self) -> int:
        return len(self.qpos)


class ReferenceTable:
    """Every clip of a library as a :class:`ReferenceTrack`, concatenated into ``[F, ...]`` tensors."""

    def __init__(self, library: MotionLibrary, fps: float, device: torch.device, hold_frames: int = 0):
        self.tracks = [ReferenceTrack.of(clip, fps, hold_frames=hold_frames) for clip in library.clips]
        lengths = np.array([len(t) for t in self.tracks])
        if (lengths < 2).any():
            raise ValueError(f"tracking needs clips of at least 2 frames at {fps} fps; clips "
                             f"{[library.names[i] for i in np.flatnonzero(lengths < 2)]} are shorter")
        self.length = torch.as_tensor(lengths, device=device)
        self.offset = torch.cumsum(self.length, 0) - self.length

        def cat(name):
            return torch.as_tensor(np.concatenate([getattr(t, name) for t in self.tracks]), device=device)

        self.qpos, self.qvel, self.future, self.record = cat("qpos"), cat("qvel"), cat("future"), cat("record")


@functools.lru_cache(maxsize=8)
def reference_table(library: MotionLibrary, fps: float, device: torch.device, hold_frames: int = 0) -> ReferenceTable:
    """The :class:`ReferenceTable` of ``library`` at ``fps`` (built once per process and library)."""
    return ReferenceTable(library, fps, device, hold_frames)


@functools.cache
def default_tracking_clips() -> tuple[MotionClip, ...]:
    """The built-in motions: one synthesized clip per task (cached per process)."""
    from physiflow.motion import TASKS, synthesize

    return tuple(synthesize(task, seed=0).clip for task in TASKS)


# ----------------------------------------------------------------------------- reward terms
Quantities = dict[str, torch.Tensor]
"""What the reward terms read, computed once per step (``[N, ...]`` each; see :meth:`TrackingBatch.outputs`)."""

REWARD_TERMS: dict[str, Callable[[Quantities], torch.Tensor]] = {
    "joint_pos": lambda q: q["joint_diff"].square().mean(dim=1),
    "body_pos": lambda q: (q["body_local"] - q["ref_body_local"]).square().sum(dim=-1).mean(dim=1),
    "root_height": lambda q: q["height_error"].square(),
    "root_orientation": lambda q: q["tilt"].square(),
    "root_yaw": lambda q: q["yaw_error"].square(),
    "root_lin_vel": lambda q: q["lin_vel_error"].square().sum(dim=1),
    "root_ang_vel": lambda q: q["ang_vel_error"].square().sum(dim=1),
    "anchor_pos": lambda q: q["anchor_pos_error"].square(),
    "anchor_ori": lambda q: q["anchor_ori_error"].square(),
    "action_rate": lambda q: (q["last_action"] - q["previous_action"]).square().sum(dim=1),
    "joint_limit": lambda q: (q["joints"] - q["soft_high"]).clamp(min=0).sum(dim=1)
    + (q["soft_low"] - q["joints"]).clamp(min=0).sum(dim=1),
    "foot_slip": lambda q: (q["feet_vel"].square().sum(dim=-1) * (q["feet_height"] < 0.06)).sum(dim=1),
}
"""Each reward term's measure ``[N]``, by :class:`TrackingRewards` field: a squared error for a kernel
term, a penalty for a weighted one. :func:`reward_terms` turns measures into the terms that sum to the reward."""


def reward_terms(quantities: Quantities, rewards: TrackingRewards) -> dict[str, torch.Tensor]:
    """The reward's terms ``[N]`` each (kernels positive, penalties negative), by field name."""
    terms = {}
    for f in dataclasses.fields(rewards):
        measure = REWARD_TERMS[f.name](quantities)
        weight = getattr(rewards, f.name)
        if isinstance(weight, tuple):
            terms[f.name] = weight[0] * torch.exp(-measure / (weight[1] * weight[1]))
        else:
            terms[f.name] = -weight * measure
    return terms


# ----------------------------------------------------------------------------- the batch
class TrackingStep(NamedTuple):
    """A step's outputs for a batch (``[N, ...]`` each)."""

    reward: torch.Tensor  # [N]
    terms: dict[str, torch.Tensor]  # [N] each, summing to the reward
    observation: dict[str, torch.Tensor]  # student [N, S], teacher [N, T], reference_joint_pos [N, 29]
    metrics: torch.Tensor  # [N, 3] in METRICS order
    failed: torch.Tensor  # [N] bool: fell, or height or tilt error too large
    clip_over: torch.Tensor  # [N] bool: the reference has no next frame (a truncation)


def _heading_frames(rotation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Yaw ``[N]`` of rotation matrices ``[N, 3, 3]`` and the yaw rotations ``Rz [N, 3, 3]`` (world from heading)."""
    yaw = matrix_yaw(rotation)
    return yaw, yaw_to_matrix(yaw)


def _future_observation(future: torch.Tensor, root: torch.Tensor, rz: torch.Tensor) -> torch.Tensor:
    """``[N, K * 38]``: per future frame ``[N, K, 41]``, joints, root position relative to the robot and root 6D
    rotation (columns 0 and 1 of the rotation relative to the robot's heading), in the robot's heading frame."""
    n, k = future.shape[:2]
    rel = (future[..., NUM_JOINTS : NUM_JOINTS + 3] - root[:, None]) @ rz
    rotation = future[..., NUM_JOINTS + 3 :].reshape(n, k, 3, 3)
    rot6d = (rz.transpose(1, 2)[:, None] @ rotation[..., :2]).transpose(-1, -2).reshape(n, k, 6)
    return torch.cat([future[..., :NUM_JOINTS], rel, rot6d], dim=-1).reshape(n, -1)


def reference_features(state: torch.Tensor, frames: torch.Tensor, *, dt: float = 0.02) -> torch.Tensor:
    """The tracker's 41-d reference features of motion ``frames [B, K, 38]`` (heading frame of ``state``).

    The tracking environment's layout (joint positions 29, root linear velocity in the frame's
    heading 3, root angular velocity in the root frame 3, root height 1, gravity in the root frame 3,
    sin/cos of the frame's yaw relative to the robot 2), with backward differences for the velocities.
    The environment computes its reference features with it too. Differentiable.
    """
    previous = torch.cat([state[:, None], frames[:, :-1]], dim=1)
    rot = rot6d_to_matrix(frames[..., 3:9])  # [B, K, 3, 3], yaw relative to the robot's heading
    rot_prev = rot6d_to_matrix(previous[..., 3:9])
    yaw = matrix_yaw(rot)
    cos, sin = torch.cos(yaw), torch.sin(yaw)
    velocity = (frames[..., :3] - previous[..., :3]) / dt
    lin_heading = torch.stack([cos * velocity[..., 0] + sin * velocity[..., 1],
                               -sin * velocity[..., 0] + cos * velocity[..., 1], velocity[..., 2]], dim=-1)
    relative = rot_prev.transpose(-1, -2) @ rot
    skew = 0.5 * (relative - relative.transpose(-1, -2))
    ang_local = torch.stack([skew[..., 2, 1], skew[..., 0, 2], skew[..., 1, 0]], dim=-1) / dt
    gravity = -rot[..., 2, :]
    return torch.cat([frames[..., 9:], lin_heading, ang_local, frames[..., 2:3], gravity, sin[..., None],
                      cos[..., None]], dim=-1)


def anchor_error(robot_pos: torch.Tensor, robot_rot: torch.Tensor, ref_pos: torch.Tensor, ref_rot: torch.Tensor,
                 mode: str = "pose") -> torch.Tensor:
    """The student's anchor input ``[N, ANCHOR_DIMS[mode]]``: the reference anchor ``(ref_pos [N, 3], ref_rot
    [N, 3, 3])`` in the frame of the robot's ``(robot_pos, robot_rot)`` — position (``"pose"`` only), then
    the first two columns of the relative rotation. Differentiable; the env and the controller both use it."""
    relative = robot_rot.transpose(1, 2) @ ref_rot
    rot6d = relative[..., :2].transpose(-1, -2).reshape(len(relative), 6)
    if mode == "orientation":
        return rot6d
    if mode == "none":
        return rot6d[:, :0]
    position = ((ref_pos - robot_pos)[:, None] @ robot_rot)[:, 0]
    return torch.cat([position, rot6d], dim=1)


def state_anchor_error(robot: torch.Tensor, reference: torch.Tensor, mode: str, kinematics) -> torch.Tensor:
    """:func:`anchor_error` of 38-d states ``robot [N, 38]`` and ``reference [N, 38]`` (same frame), with the
    anchor poses from ``kinematics`` (a :class:`~physiflow.robot.kinematics.TorchForwardKinematics`)."""
    from physiflow.robot.conventions import unpack_state

    poses = []
    for state in (robot, reference):
        s = unpack_state(state.double())
        positions, quats = kinematics(s.root_pos, s.root_quat, s.joint_pos)
        poses += [positions[:, KEY_INDEX[ANCHOR]], quat_to_matrix(quats[:, KEY_INDEX[ANCHOR]])]
    return anchor_error(*poses, mode).to(robot.dtype)


def rotation_angle(relative: torch.Tensor) -> torch.Tensor:
    """Angle ``[N]`` of rotation matrices ``[N, 3, 3]`` (rad)."""
    cos = (relative.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0
    return torch.arccos(cos.clamp(-1.0, 1.0))


class TrackingBatch:
    """The tracking task of N envs (``[N, ...]`` tensors on ``device``); see the module docstring.

    Args:
        library: the motions (one library shared by the batch: adaptive sampling weights).
        config: the task configuration.
        randoms: one ``RandomState`` per env (RSI draws; shared with the env's :class:`ControlBatch`).
        soft_limits: joint ranges ``(low [29], high [29])`` past which the joint-limit penalty counts.
    """

    def __init__(self, library: MotionLibrary, config: TrackingConfig, randoms: Sequence[np.random.RandomState], *,
                 soft_limits: tuple[np.ndarray, np.ndarray], device: str | torch.device = "cpu"):
        n = len(randoms)
        self.library, self.config, self.randoms, self.device = library, config, list(randoms), torch.device(device)
        self.fps = 1.0 / config.control_dt
        self.table = reference_table(library, self.fps, self.device, round(config.hold_seconds * self.fps))
        self.clip_id = torch.zeros(n, dtype=torch.long, device=self.device)
        self.frame = torch.zeros(n, dtype=torch.long, device=self.device)
        self.privileged = torch.zeros(n, PRIVILEGED_PARAMS_DIM, dtype=torch.float64, device=self.device)
        self.soft_low, self.soft_high = (torch.as_tensor(x, device=self.device) for x in soft_limits)
        noise = config.randomization.observation_noise * np.array([25.0] * 3 + [5.0] * 6)
        self._anchor_noise = torch.as_tensor(noise[-ANCHOR_DIMS[config.anchor_observation]:] if
                                             ANCHOR_DIMS[config.anchor_observation] else noise[:0], device=self.device)
        self._future_offsets = torch.as_tensor(config.future_steps, device=self.device)
        self.action_scale = torch.as_tensor(joint_action_scale(
            action_scaling=config.action_scaling, action_scale=config.action_scale, pd_gains=config.pd_gains),
            device=self.device)  # [29]
        self.seated_clip = torch.tensor([clip.seat is not None for clip in library.clips], device=self.device)

    def __len__(self) -> int:
        return len(self.randoms)

    # ----------------------------------------------------------------- episodes
    def reset(self, rows: np.ndarray, params: Sequence[dict[str, np.ndarray]], *,
              clip_ids: Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Draw a clip and start phase for each env of ``rows`` (or start ``clip_ids [k]`` at their first frame);
        returns their start states ``qpos [k, 36]``, ``qvel [k, 35]`` (the reference's, with ``start_noise``).
        ``params``: their episodes' randomisation (the teacher sees it)."""
        if clip_ids is not None and not all(0 <= int(c) < len(self.library) for c in clip_ids):
            raise ValueError(f"clip_id must index the library's {len(self.library)} clips, got {list(clip_ids)}")
        clips, starts = [], []
        for k, i in enumerate(rows):
            generator = torch.Generator().manual_seed(int(self.randoms[i].randint(2**31 - 1)))
            if clip_ids is None:
                drawn, times = self.library.sample(1, adaptive=self.config.adaptive_sampling, generator=generator)
                clip = int(drawn[0])
                start = round(float(times[0]) * self.fps) if self.config.random_start else 0
            else:
                clip, start = int(clip_ids[k]), 0
            clips.append(clip)
            clip_frames = len(self.table.tracks[clip]) - round(self.config.hold_seconds * self.fps)
            starts.append(min(start, clip_frames - 2))
        rows_t = torch.as_tensor(rows, device=self.device)
        self.clip_id[rows_t] = torch.as_tensor(clips, device=self.device)
        self.frame[rows_t] = torch.as_tensor(starts, device=self.device)
        self.privileged[rows_t] = torch.as_tensor(np.stack([privileged_vector(p) for p in params]),
                                                  device=self.device)
        index = self.table.offset[self.clip_id[rows_t]] + self.frame[rows_t]
        qpos, qvel = self.table.qpos[index].cpu().numpy(), self.table.qvel[index].cpu().numpy()
        return self._perturbed(rows, qpos, qvel)

    def _perturbed(self, rows: np.ndarray, qpos: np.ndarray, qvel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Start states moved by ``config.start_noise`` (uniform draws from each env's stream)."""
        noise = self.config.start_noise
        if noise == StartNoise():
            return qpos, qvel
        qpos, qvel = qpos.copy(), qvel.copy()
        lo, hi = self.soft_low.cpu().numpy(), self.soft_high.cpu().numpy()
        for k, i in enumerate(rows):
            r = self.randoms[i]
            qpos[k, :3] += r.uniform(-1, 1, 3) * noise.position
            turn = axis_angle_to_quat(torch.as_tensor(r.uniform(-1, 1, 3) * noise.orientation))
            qpos[k, 3:7] = quat_mul(torch.as_tensor(qpos[k, 3:7]), turn).numpy()
            qvel[k, :3] += r.uniform(-1, 1, 3) * noise.linear_velocity
            qvel[k, 3:6] += r.uniform(-1, 1, 3) * noise.angular_velocity
            qpos[k, 7:] = np.clip(qpos[k, 7:] + r.uniform(-1, 1, NUM_JOINTS) * noise.joints, lo, hi)
        return qpos, qvel

    def seats(self, rows: np.ndarray) -> list:
        """The :class:`~physiflow.motion.clip.Seat` (or ``None``) of each env's clip in ``rows``."""
        return [self.library.clips[int(self.clip_id[i])].seat for i in rows]

    def record_episode_ends(self, rows: torch.Tensor, failed: torch.Tensor) -> None:
        """Tell the library whether each episode of ``rows`` failed at its current phase (adaptive sampling)."""
        if len(rows):
            self.library.record_outcomes(self.clip_id[rows], self.frame[rows].double() / self.fps, failed)

    def targets(self, action: torch.Tensor) -> torch.Tensor:
        """PD targets ``[N, 29]`` of ``action [N, 29]`` for the step to the next reference frame."""
        if self.config.action_mode == "absolute":
            return action
        next_frame = torch.minimum(self.frame + 1, self.table.length[self.clip_id] - 1)  # held at the end
        next_frame = self.table.offset[self.clip_id] + next_frame
        return self.table.qpos[next_frame, 7:] + self.action_scale.to(action.dtype) * action

    def assist_wrench(self, state: dict[str, torch.Tensor], scale: float) -> torch.Tensor:
        """``[N, 6]`` world force (N) and torque (N m) on the pelvis: :class:`PelvisAssist`'s spring-dampers toward
        the reference's next frame times ``scale``, on the envs whose clip has a seat (zero on the others)."""
        a, n = self.config.assist, len(self)
        index = self.table.offset[self.clip_id] + torch.minimum(self.frame + 1, self.table.length[self.clip_id] - 1)
        ref_qpos, ref_qvel = self.table.qpos[index], self.table.qvel[index]
        qpos, qvel, rotation = state["qpos"], state["qvel"], state["pelvis_rotation"]
        ref_rotation = quat_to_matrix(ref_qpos[:, 3:7])
        force = a.stiffness * (ref_qpos[:, :3] - qpos[:, :3]) + a.damping * (ref_qvel[:, :3] - qvel[:, :3])
        error = quat_to_axis_angle(matrix_to_quat(ref_rotation @ rotation.transpose(1, 2)))  # world frame
        spin = (rotation @ qvel[:, 3:6, None])[..., 0]  # the free joint's angular velocity is in the body frame
        ref_spin = (ref_rotation @ ref_qvel[:, 3:6, None])[..., 0]
        torque = a.rotational_stiffness * error + a.rotational_damping * (ref_spin - spin)
        wrench = torch.cat([_saturated(force, a.max_force), _saturated(torque, a.max_torque)], dim=1)
        return scale * self.seated_clip[self.clip_id].reshape(n, 1).to(wrench.dtype) * wrench

    def advance(self, rows: torch.Tensor | None = None) -> None:
        """Move the envs ``rows`` (default: all) to their next reference frame."""
        if rows is None:
            self.frame += 1
        else:
            self.frame[rows] += 1

    # ----------------------------------------------------------------- outputs
    def outputs(self, state: dict[str, torch.Tensor], control: ControlBatch,
                rows: torch.Tensor | None = None) -> TrackingStep:
        """The step's outputs for the envs ``rows`` (default: all) in ``state`` (:meth:`PhysicsBatch.state`
        as tensors, all N rows)."""
        if rows is not None:
            state = {k: v[rows] for k, v in state.items()}
        pick = (lambda x: x) if rows is None else (lambda x: x[rows])
        clip, frame = pick(self.clip_id), pick(self.frame)
        offset, length = self.table.offset[clip], self.table.length[clip]
        record = self.table.record[offset + frame]
        future_frames = torch.minimum(frame[:, None] + self._future_offsets, length[:, None] - 1)
        future = self.table.future[offset[:, None] + future_frames]
        q = self._quantities(state, record)
        q.update(last_action=pick(control.last_action), previous_action=pick(control.previous_action),
                 soft_low=self.soft_low, soft_high=self.soft_high)
        terms = reward_terms(q, self.config.rewards)
        relative_yaw = q["relative_yaw"]
        anchor = anchor_error(q["anchor_pos"], q["anchor_rot"], q["ref_anchor_pos"], q["ref_anchor_rot"],
                              self.config.anchor_observation)
        if len(self._anchor_noise):
            rows_np = np.arange(len(self)) if rows is None else rows.cpu().numpy()
            draws = np.stack([self.randoms[i].standard_normal(len(self._anchor_noise)) for i in rows_np])
            anchor = anchor + self._anchor_noise * torch.as_tensor(draws, device=self.device)
        student = torch.cat([pick(control.proprio()), record[:, _RECORD["features"]], torch.sin(relative_yaw)[:, None],
                             torch.cos(relative_yaw)[:, None], anchor], dim=1)
        root, n = state["qpos"][:, :3], len(record)
        privileged = torch.cat([
            (state["qvel"][:, None, :3] @ state["pelvis_rotation"])[:, 0], root[:, 2:3],
            (q["ref_body_local"] - q["body_local"]).reshape(n, -1), _future_observation(future, root, q["rz"]),
            pick(self.privileged),
        ], dim=1)  # fmt: skip
        observation = {"student": student, "teacher": torch.cat([student, privileged], dim=1),
                       "reference_joint_pos": record[:, _RECORD["joints"]]}
        metrics = torch.stack([q["joint_diff"].abs().mean(dim=1), q["body_error"], q["body_error_world"],
                               q["anchor_pos_error"], q["anchor_ori_error"], q["yaw_error"].abs()], dim=1)
        c = self.config
        failed = ((root[:, 2] < c.fall_height) | (q["height_error"].abs() > c.max_height_error)
                  | (q["tilt"] > c.max_tilt_error)
                  | (q["end_effector_height_error"].abs() > c.max_end_effector_height_error).any(dim=1)
                  | ((q["ref_anchor_pos"] - q["anchor_pos"])[:, :2].norm(dim=1) > c.max_anchor_drift))
        return TrackingStep(sum(terms.values()), terms, observation, metrics, failed, frame >= length - 1)

    @staticmethod
    def _quantities(state: dict[str, torch.Tensor], record: torch.Tensor) -> Quantities:
        """Errors and frames the reward terms and observations read (``[N, ...]``)."""
        rotation, qpos, qvel = state["pelvis_rotation"], state["qpos"], state["qvel"]
        n, root = len(qpos), qpos[:, :3]
        yaw, rz = _heading_frames(rotation)
        body = state["body_pos"]
        local = (body - root[:, None]) @ rz
        relative_yaw = record[:, _RECORD["yaw"]] - yaw
        ref_gravity = record[:, _RECORD["gravity"]]
        ref_body = record[:, _RECORD["body"]].reshape(n, -1, 3)
        ref_local = record[:, _RECORD["body_local"]].reshape(n, -1, 3)
        ref_anchor_rot = record[:, _RECORD["anchor_rotation"]].reshape(n, 3, 3)
        return {
            "rz": rz, "relative_yaw": relative_yaw, "joints": qpos[:, 7:],
            "joint_diff": qpos[:, 7:] - record[:, _RECORD["joints"]], "body_local": local, "ref_body_local": ref_local,
            "body_error": (local - ref_local).norm(dim=-1).mean(dim=1),
            "body_error_world": (body - ref_body).norm(dim=-1).mean(dim=1),
            "height_error": root[:, 2] - record[:, _RECORD["height"]],
            "tilt": torch.arccos(torch.clamp((-rotation[:, 2] * ref_gravity).sum(dim=1), -1.0, 1.0)),
            "yaw_error": torch.remainder(relative_yaw + math.pi, math.tau) - math.pi,
            "lin_vel_error": (qvel[:, None, :3] @ rz)[:, 0] - record[:, _RECORD["lin_vel"]],
            "ang_vel_error": qvel[:, 3:6] - record[:, _RECORD["ang_vel"]],
            "feet_vel": state["feet_vel"], "feet_height": body[:, FEET, 2],
            "end_effector_height_error": body[:, END_EFFECTORS, 2] - ref_body[:, END_EFFECTORS, 2],
            "anchor_pos": body[:, ANCHOR], "anchor_rot": state["anchor_rotation"],
            "ref_anchor_pos": ref_body[:, ANCHOR], "ref_anchor_rot": ref_anchor_rot,
            "anchor_pos_error": (ref_body[:, ANCHOR] - body[:, ANCHOR]).norm(dim=-1),
            "anchor_ori_error": rotation_angle(state["anchor_rotation"].transpose(1, 2) @ ref_anchor_rot),
        }  # fmt: skip


def student_layout(config: TrackingConfig) -> dict[str, slice]:
    """Where each part of the ``student`` vector sits: ``proprio`` (history x 93, newest first),
    ``reference`` (the 41 reference features) and ``anchor`` (the anchor error, see ``anchor_observation``)."""
    proprio = config.history * PROPRIO_DIM
    reference = proprio + REFERENCE_DIM
    return {"proprio": slice(0, proprio), "reference": slice(proprio, reference),
            "anchor": slice(reference, reference + ANCHOR_DIMS[config.anchor_observation])}


def observation_sizes(config: TrackingConfig) -> dict[str, int]:
    """Lengths of the ``student`` and ``teacher`` vectors for a configuration."""
    student = config.history * PROPRIO_DIM + REFERENCE_DIM + ANCHOR_DIMS[config.anchor_observation]
    teacher = student + 3 + 1 + 3 * len(KEY_BODIES) + FUTURE_FRAME_DIM * len(config.future_steps)
    return {"student": student, "teacher": teacher + PRIVILEGED_PARAMS_DIM}


def tracking_bodies(physics_indices) -> dict[str, np.ndarray]:
    """The model body ids the tracking task reads: the key bodies and, among them, the feet."""
    bodies = physics_indices.bodies[KEY_INDEX]
    return {"bodies": bodies, "feet": bodies[FEET], "anchor": int(bodies[ANCHOR])}


# ----------------------------------------------------------------------------- dm_control task
class TrackingTask(G1Task):
    """Track reference motions from a :class:`MotionLibrary` in a dm_control environment: the
    :class:`TrackingBatch` of one env; see the module docstring."""

    def __init__(self, library: MotionLibrary, config: TrackingConfig | None = None, random=None):
        super().__init__(config or TrackingConfig(), random=random)
        self.library = library
        self.tracking: TrackingBatch | None = None
        self._step: TrackingStep | None = None

    def batch_bodies(self, physics: G1Physics) -> dict[str, np.ndarray]:
        return tracking_bodies(physics.indices())

    def _batch(self, physics: G1Physics) -> TrackingBatch:
        if self.tracking is None:
            limits = self.physics_view(physics).soft_joint_limits()
            self.tracking = TrackingBatch(self.library, self.config, [self.random], soft_limits=limits)
        return self.tracking

    @property
    def frame(self) -> int:
        """The current reference frame of the clip."""
        return int(self.tracking.frame[0])

    @property
    def reference(self) -> ReferenceTrack:
        """The episode's reference motion."""
        return self.tracking.table.tracks[int(self.tracking.clip_id[0])]

    # ----------------------------------------------------------------- episodes
    def _set_initial_state(self, physics: G1Physics) -> None:
        qpos, qvel = self._batch(physics).reset(self._ROW, [self.params])
        place_seat(physics.model.ptr, self.tracking.seats(self._ROW)[0])
        physics.set_state(qpos[0], qvel[0])
        self._step = None

    def action_to_targets(self, action: np.ndarray, physics: G1Physics) -> np.ndarray:
        return self.tracking.targets(torch.as_tensor(action)[None])[0].numpy()

    def before_step(self, action, physics: G1Physics) -> None:
        super().before_step(action, physics)
        self.tracking.advance()
        self._step = None

    def end_episode(self, discount: float) -> None:
        """Tell the library whether the episode failed at its current phase (adaptive sampling)."""
        self.tracking.record_episode_ends(torch.zeros(1, dtype=torch.long), torch.tensor([discount == 0.0]))

    # ----------------------------------------------------------------- outputs
    def _outputs(self, physics: G1Physics) -> TrackingStep:
        if self._step is None:
            self._step = self.tracking.outputs(self.state(physics), self.control)
        return self._step

    def observation_spec(self, physics: G1Physics) -> dict[str, specs.Array]:
        sizes = observation_sizes(self.config)
        shapes = {"student": (sizes["student"],), "teacher": (sizes["teacher"],),
                  "reference_joint_pos": (NUM_JOINTS,), "metrics": (len(METRICS),)}
        out = {k: specs.Array(shape, np.float64, name=k) for k, shape in shapes.items()}
        out["action_clipped"] = specs.Array((1,), np.bool_, name="action_clipped")
        return out

    def get_observation(self, physics: G1Physics) -> dict[str, np.ndarray]:
        step = self._outputs(physics)
        out = {k: v[0].numpy() for k, v in step.observation.items()}
        out["metrics"] = step.metrics[0].numpy()
        out["action_clipped"] = np.array([self.action_clipped])
        return out

    def get_reward(self, physics: G1Physics) -> float:
        return float(self._outputs(physics).reward[0])

    def get_termination(self, physics: G1Physics):
        """0 (failure: fall, height or tilt error), 1 (the clip is over: a truncation) or None."""
        step = self._outputs(physics)
        return 0.0 if bool(step.failed[0]) else (1.0 if bool(step.clip_over[0]) else None)
