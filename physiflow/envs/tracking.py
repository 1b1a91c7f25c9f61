"""Motion-tracking task (stage 1, the "Cerebellar brain"'s training ground).

Each episode draws a clip and a start phase from a :class:`~physiflow.motion.MotionLibrary` (adaptive:
phases where the policy failed are drawn more often), initialises the robot on the reference state
(RSI), and rewards tracking with exponential kernels in the style of BeyondMimic/TWIST.

Observations (``get_observation``):

* ``student`` — deployable: proprioception history (``history`` x 93: gyro, gravity in the pelvis frame,
  joint positions, joint velocities, last action) + the current reference frame (41: joint positions,
  root linear velocity in the reference heading frame, root angular velocity in the reference root frame,
  root height, gravity in the reference root frame, sin/cos of the reference yaw relative to the robot's).
* ``teacher`` — privileged: the student's vector + root linear velocity in the pelvis frame (3), pelvis
  height (1), key-body position errors in the robot's heading frame (14 x 3), ``future_steps`` reference
  frames (each: joint positions 29, root position relative to the robot 3, root 6D rotation relative to
  the robot's heading 6) and the randomised physical parameters (13).
* ``reference_joint_pos`` — the current reference joints (what residual actions are added to).
* ``metrics`` — ``joint_error_rad`` (mean |q - q_ref|), ``body_pos_error_m`` (mean key-body error,
  root-relative in the heading frame), ``body_pos_error_world_m``.

A step's reward, observations and termination all come from :func:`tracking_outputs`, vectorised over a
batch of environments (:meth:`TrackingTask.batch_outputs`; a single dm_control env is a batch of one).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np
import torch

from physiflow.envs.base import NUM_JOINTS, PROPRIO_DIM, ControlConfig, G1Task
from physiflow.envs.physics import G1Physics
from physiflow.envs.randomization import privileged_vector
from physiflow.motion.clip import MotionClip
from physiflow.motion.library import MotionLibrary
from physiflow.robot.conventions import quat_to_matrix
from physiflow.robot.g1 import G1_BODY_NAMES

KEY_BODIES: tuple[str, ...] = (
    "pelvis", "left_hip_roll_link", "left_knee_link", "left_ankle_roll_link", "right_hip_roll_link",
    "right_knee_link", "right_ankle_roll_link", "torso_link", "left_shoulder_roll_link", "left_elbow_link",
    "left_wrist_yaw_link", "right_shoulder_roll_link", "right_elbow_link", "right_wrist_yaw_link",
)  # fmt: skip
KEY_INDEX = np.array([G1_BODY_NAMES.index(b) for b in KEY_BODIES])
FEET = np.array([KEY_BODIES.index("left_ankle_roll_link"), KEY_BODIES.index("right_ankle_roll_link")])
REFERENCE_DIM = NUM_JOINTS + 3 + 3 + 1 + 3 + 2
FUTURE_FRAME_DIM = NUM_JOINTS + 3 + 6
FUTURE_RECORD_DIM = NUM_JOINTS + 3 + 9  # a future frame as stored: joints, root position, root rotation matrix
_RECORD = {"joints": slice(0, 29), "lin_vel": slice(29, 32), "ang_vel": slice(32, 35), "height": 35,
           "gravity": slice(36, 39), "features": slice(0, 39), "yaw": 39, "body_local": slice(40, 82),
           "body": slice(82, 124)}  # fmt: skip  # columns of ReferenceTrack.record
PRIVILEGED_PARAMS_DIM = 13


@dataclass(frozen=True)
class TrackingRewards:
    """Weights and kernel widths of the tracking reward (kernel: ``w * exp(-error^2 / width^2)``)."""

    joint_pos: tuple[float, float] = (0.5, 0.3)  # (weight, RMS joint error width, rad)
    body_pos: tuple[float, float] = (1.0, 0.1)  # root-relative key-body RMS error (m)
    root_height: tuple[float, float] = (0.5, 0.05)  # m
    root_orientation: tuple[float, float] = (0.5, 0.3)  # angle between gravity directions (rad)
    root_yaw: tuple[float, float] = (0.5, 0.4)  # wrapped heading error (rad); the terms above are yaw-blind
    root_lin_vel: tuple[float, float] = (0.5, 0.5)  # heading-frame velocity error (m/s)
    root_ang_vel: tuple[float, float] = (0.25, 1.5)  # rad/s
    action_rate: float = 0.02  # penalty on |a_t - a_{t-1}|^2
    joint_limit: float = 1.0  # penalty on the excursion beyond 95 % of a joint range (rad)
    foot_slip: float = 0.1  # penalty on |v_xy|^2 of a foot on the ground (m/s)


@dataclass(frozen=True)
class TrackingConfig(ControlConfig):
    """Tracking task configuration (see the module docstring for observations)."""

    action_mode: str = "residual"  # "residual": target = reference + scale * action; "absolute": target = action
    action_scale: float = 0.25
    future_steps: tuple[int, ...] = (1, 2, 5, 10, 25)  # reference frames ahead (control steps) for the teacher
    random_start: bool = True  # reference-state initialisation at a random phase (else at the clip start)
    adaptive_sampling: bool = True
    max_height_error: float = 0.25  # terminate when |root height - reference| exceeds this (m)
    max_tilt_error: float = 1.0  # ... or the pelvis tilts this far (rad) from the reference's
    rewards: TrackingRewards = field(default_factory=TrackingRewards)

    def __post_init__(self):
        if self.action_mode not in ("residual", "absolute"):
            raise ValueError(f"action_mode must be 'residual' or 'absolute', got {self.action_mode!r}")


@dataclass
class ReferenceTrack:
    """One clip resampled to the control rate, with what the task reads every step (numpy)."""

    qpos: np.ndarray  # [T, 36]
    joint_vel: np.ndarray  # [T, 29]
    root_lin_vel_world: np.ndarray  # [T, 3]
    root_ang_vel_local: np.ndarray  # [T, 3]
    future: np.ndarray  # [T, 29 + 3 + 9] joints, root position and root rotation (flattened), for future frames
    record: np.ndarray  # [T, 124] what one step reads (columns: _RECORD): features, yaw, body_pos_local, body_pos

    @classmethod
    def of(cls, clip: MotionClip, fps: float) -> ReferenceTrack:
        clip = clip if abs(clip.fps - fps) < 1e-9 else clip.resample(fps)
        rot = quat_to_matrix(torch.tensor(clip.root_quat)).numpy()  # [T, 3, 3]
        ang_local = np.einsum("tji,tj->ti", rot, clip.root_ang_vel)
        features = np.concatenate([clip.qpos[:, 7:], clip.root_lin_vel_heading, ang_local, clip.qpos[:, 2:3],
                                   -rot[:, 2, :]], axis=1)  # the yaw-independent part of the student's reference
        record = np.concatenate([features, clip.heading[:, None], clip.body_pos_heading[:, KEY_INDEX].reshape(-1, 42),
                                 clip.body_pos[:, KEY_INDEX].reshape(-1, 42)], axis=1)
        future = np.concatenate([clip.qpos[:, 7:], clip.qpos[:, :3], rot.reshape(-1, 9)], axis=1)
        return cls(qpos=clip.qpos, joint_vel=clip.joint_vel, root_lin_vel_world=clip.root_lin_vel,
                   root_ang_vel_local=ang_local, future=future, record=record)

    def __len__(self) -> int:
        return len(self.qpos)


@functools.cache
def default_tracking_clips() -> tuple[MotionClip, ...]:
    """The built-in motions: one synthesized clip per task (cached per process)."""
    from physiflow.motion import TASKS, synthesize

    return tuple(synthesize(task, seed=0).clip for task in TASKS)


class TrackingTask(G1Task):
    """Track reference motions from a :class:`MotionLibrary`; see the module docstring."""

    def __init__(self, library: MotionLibrary, config: TrackingConfig | None = None, random=None):
        super().__init__(config or TrackingConfig(), random=random)
        self.library = library
        self._tracks: dict[int, ReferenceTrack] = {}
        self.fps = 1.0 / self.config.control_dt
        self._future_offsets = np.asarray(self.config.future_steps, dtype=int)

    # ----------------------------------------------------------------- episodes
    def track(self, clip_id: int) -> ReferenceTrack:
        if clip_id not in self._tracks:
            self._tracks[clip_id] = ReferenceTrack.of(self.library.clips[clip_id], self.fps)
        return self._tracks[clip_id]

    def _set_initial_state(self, physics: G1Physics) -> None:
        generator = torch.Generator().manual_seed(int(self.random.randint(2**31 - 1)))
        clip_ids, times = self.library.sample(1, adaptive=self.config.adaptive_sampling, generator=generator)
        self.clip_id = int(clip_ids[0])
        self.reference = self.track(self.clip_id)
        start = round(float(times[0]) * self.fps) if self.config.random_start else 0
        self.frame = self.start_frame = min(start, len(self.reference) - 2)
        ref = self.reference
        qvel = np.concatenate([ref.root_lin_vel_world[self.frame], ref.root_ang_vel_local[self.frame],
                               ref.joint_vel[self.frame]])
        physics.set_state(ref.qpos[self.frame], qvel)
        self._cache = None  # the outputs of the previous episode's last step
        self._privileged = privileged_vector(self.params)
        self._key_bodies = physics._index()["bodies"][KEY_INDEX]
        self._feet, self._pelvis = self._key_bodies[FEET], physics._index()["pelvis"]
        lo, hi = physics.model.ptr.jnt_range[1:].T
        margin = 0.025 * (hi - lo)
        self._soft_limits = (lo + margin, hi - margin)

    def record_episode_end(self, failed: bool) -> None:
        """Tell the library whether the episode failed at its current phase (adaptive sampling)."""
        time = torch.tensor([self.frame / self.fps], dtype=torch.float64)
        self.library.record_outcomes(torch.tensor([self.clip_id]), time, torch.tensor([failed]))

    def action_to_targets(self, action: np.ndarray, physics: G1Physics) -> np.ndarray:
        if self.config.action_mode == "absolute":
            return action
        return self.reference.qpos[self.frame + 1, 7:] + self.config.action_scale * action

    def before_step(self, action, physics: G1Physics) -> None:
        super().before_step(action, physics)
        self.frame += 1
        self._cache = None

    # ----------------------------------------------------------------- per-step outputs
    def _row(self, physics: G1Physics) -> np.ndarray:
        """Everything one step's outputs read, as one vector in ``_layout`` order."""
        ref, f, d = self.reference, self.frame, physics.data
        future = ref.future[np.minimum(f + self._future_offsets, len(ref) - 1)]
        previous = self._history[1][-NUM_JOINTS:] if len(self._history) > 1 else self.last_action
        return np.concatenate([
            d.qpos[0:3], physics.joint_pos(), d.qvel[0:6], d.xpos[self._key_bodies].reshape(-1),
            d.xmat[self._pelvis], d.cvel[self._feet, 3:5].reshape(-1), ref.record[f], future.reshape(-1),
            self.proprio_history(), self.last_action, previous, self._privileged,
        ])  # fmt: skip

    @functools.cached_property
    def _layout(self) -> dict[str, slice]:
        """Where each input of :func:`tracking_outputs` sits in :meth:`_row`."""
        sizes = {"root": 3, "joints": NUM_JOINTS, "root_vel": 6, "body": 3 * len(KEY_BODIES), "pelvis_rotation": 9,
                 "feet_vel": 4, "record": 124, "future": FUTURE_RECORD_DIM * len(self._future_offsets),
                 "history": self.config.history * PROPRIO_DIM, "last_action": NUM_JOINTS, "previous_action": NUM_JOINTS,
                 "privileged": PRIVILEGED_PARAMS_DIM}  # fmt: skip
        bounds = np.cumsum([0, *sizes.values()])
        return {name: slice(int(a), int(b)) for name, a, b in zip(sizes, bounds[:-1], bounds[1:], strict=True)}

    @classmethod
    def batch_outputs(cls, tasks: list[TrackingTask], physics: list[G1Physics]) -> list[tuple]:
        """``(reward, observation, termination)`` of each task after its step, computed in one vectorised
        pass (:func:`tracking_outputs`); the tasks must share one configuration."""
        config = tasks[0].config
        if any(t.config is not config and t.config != config for t in tasks):
            raise ValueError("batch_outputs needs tasks with one configuration")
        rows = np.stack([t._row(p) for t, p in zip(tasks, physics, strict=True)])
        inputs = {name: rows[:, part] for name, part in tasks[0]._layout.items()}
        reward, observation, failed = tracking_outputs(inputs, config, tasks[0]._soft_limits)
        names, values = list(observation), list(observation.values())
        return [(float(r), dict(zip(names, (v[i] for v in values), strict=True)),
                 0.0 if f else (1.0 if t.frame >= len(t.reference) - 1 else None))
                for i, (r, f, t) in enumerate(zip(reward.tolist(), failed.tolist(), tasks, strict=True))]

    def _outputs(self, physics: G1Physics) -> tuple[float, dict, float | None]:
        if getattr(self, "_cache", None) is None:
            self._cache = self.batch_outputs([self], [physics])[0]
        return self._cache

    def get_observation(self, physics: G1Physics):
        return self._outputs(physics)[1]

    def get_reward(self, physics: G1Physics) -> float:
        return self._outputs(physics)[0]

    def get_termination(self, physics: G1Physics):
        """0 (failure: fall, height or tilt error), 1 (the clip is over: a truncation) or None."""
        return self._outputs(physics)[2]

    def end_episode(self, discount: float) -> None:
        """Tell the library whether the episode failed at its current phase (adaptive sampling)."""
        self.record_episode_end(failed=discount == 0.0)


def _heading_frames(rotation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Yaw ``[N]`` of rotation matrices ``[N, 3, 3]`` and the yaw rotations ``Rz [N, 3, 3]`` (world from heading)."""
    yaw = np.arctan2(rotation[:, 1, 0], rotation[:, 0, 0])
    c, s = np.cos(yaw), np.sin(yaw)
    rz = np.zeros_like(rotation)
    rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = c, -s, s, c, 1.0
    return yaw, rz


def _future_observation(future: np.ndarray, root: np.ndarray, rz: np.ndarray) -> np.ndarray:
    """``[N, K * 38]``: per future frame ``[N, K, 41]``, joints, root position relative to the robot and root 6D
    rotation (columns 0 and 1 of the rotation relative to the robot's heading), in the robot's heading frame."""
    n, k = future.shape[:2]
    rel = (future[..., NUM_JOINTS : NUM_JOINTS + 3] - root[:, None]) @ rz
    rotation = future[..., NUM_JOINTS + 3 :].reshape(n, k, 3, 3)
    rot6d = (rz.transpose(0, 2, 1)[:, None] @ rotation[..., :2]).transpose(0, 1, 3, 2).reshape(n, k, 6)
    return np.concatenate([future[..., :NUM_JOINTS], rel, rot6d], axis=-1).reshape(n, -1)


def _kernel_terms(rewards: TrackingRewards) -> tuple[np.ndarray, np.ndarray]:
    """Weights and squared widths ``[7, 1]`` of the kernels, in :func:`tracking_outputs`'s order."""
    terms = (rewards.joint_pos, rewards.body_pos, rewards.root_height, rewards.root_orientation, rewards.root_yaw,
             rewards.root_lin_vel, rewards.root_ang_vel)
    return np.array([[w] for w, _ in terms]), np.array([[width * width] for _, width in terms])


def tracking_outputs(x: dict[str, np.ndarray], config: TrackingConfig, soft_limits: tuple[np.ndarray, np.ndarray]):
    """Reward ``[N]``, observations (see the module docstring; ``[N, ...]`` each) and failures ``[N]`` of a batch.

    ``x`` holds the rows of ``TrackingTask._layout`` (``[N, size]`` each): robot state, the reference
    record of the current frame, future reference frames, proprioception history and actions.
    """
    n, k = len(x["root"]), len(KEY_BODIES)
    rotation = x["pelvis_rotation"].reshape(n, 3, 3)
    yaw, rz = _heading_frames(rotation)
    root, body, joints, rec = x["root"], x["body"].reshape(n, k, 3), x["joints"], x["record"]
    ref_joints, ref_yaw, ref_gravity = rec[:, _RECORD["joints"]], rec[:, _RECORD["yaw"]], rec[:, _RECORD["gravity"]]
    ref_local = rec[:, _RECORD["body_local"]].reshape(n, k, 3)
    ref_body = rec[:, _RECORD["body"]].reshape(n, k, 3)
    local = (body - root[:, None]) @ rz
    joint_diff = joints - ref_joints
    squares = np.square(np.stack([local - ref_local, body - ref_body])).sum(axis=-1)  # [2, N, K]
    tilt = np.arccos(np.clip((-rotation[:, 2] * ref_gravity).sum(axis=1), -1.0, 1.0))
    relative_yaw = ref_yaw - yaw
    student = np.concatenate([x["history"], rec[:, _RECORD["features"]], np.sin(relative_yaw)[:, None],
                              np.cos(relative_yaw)[:, None]], axis=1)
    lin_vel_world = x["root_vel"][:, None, :3]
    privileged = np.concatenate([
        (lin_vel_world @ rotation)[:, 0], root[:, 2:3], (ref_local - local).reshape(n, -1),
        _future_observation(x["future"].reshape(n, -1, FUTURE_RECORD_DIM), root, rz), x["privileged"],
    ], axis=1)  # fmt: skip
    errors = np.sqrt(squares).sum(axis=-1) / k
    observation = {"student": student, "teacher": np.concatenate([student, privileged], axis=1),
                   "reference_joint_pos": ref_joints.copy(),
                   "metrics": np.stack([np.abs(joint_diff).sum(axis=1) / NUM_JOINTS, errors[0], errors[1]], axis=1)}
    lin_vel = (lin_vel_world @ rz)[:, 0] - rec[:, _RECORD["lin_vel"]]
    ang_error = x["root_vel"][:, 3:] - rec[:, _RECORD["ang_vel"]]
    yaw_error = np.remainder(relative_yaw + math.pi, math.tau) - math.pi
    height_error = root[:, 2] - rec[:, _RECORD["height"]]
    errors_sq = np.stack([
        np.square(joint_diff).sum(axis=1) / NUM_JOINTS, squares[0].sum(axis=1) / k, np.square(height_error),
        np.square(tilt), np.square(yaw_error), np.square(lin_vel).sum(axis=1), np.square(ang_error).sum(axis=1),
    ])  # fmt: skip
    weights, widths_sq = _kernel_terms(config.rewards)
    reward = (weights * np.exp(-errors_sq / widths_sq)).sum(axis=0) - _penalties(x, body, soft_limits, config.rewards)
    failed = ((root[:, 2] < config.fall_height) | (np.abs(height_error) > config.max_height_error)
              | (tilt > config.max_tilt_error))
    return reward, observation, failed


def _penalties(x: dict[str, np.ndarray], body: np.ndarray, soft_limits, w: TrackingRewards) -> np.ndarray:
    """Action-rate, joint-limit and foot-slip penalties ``[N]``."""
    delta = x["last_action"] - x["previous_action"]
    lo, hi = soft_limits
    q = x["joints"]
    limit = np.maximum(q - hi, 0.0).sum(axis=1) + np.maximum(lo - q, 0.0).sum(axis=1)
    feet_vel = x["feet_vel"].reshape(len(q), 2, 2)
    on_ground = body[:, FEET, 2] < 0.06
    slip = (np.square(feet_vel).sum(axis=-1) * on_ground).sum(axis=1)
    return w.action_rate * np.square(delta).sum(axis=1) + w.joint_limit * limit + w.foot_slip * slip


def observation_sizes(config: TrackingConfig) -> dict[str, int]:
    """Lengths of the ``student`` and ``teacher`` vectors for a configuration."""
    student = config.history * PROPRIO_DIM + REFERENCE_DIM
    teacher = student + 3 + 1 + 3 * len(KEY_BODIES) + FUTURE_FRAME_DIM * len(config.future_steps)
    return {"student": student, "teacher": teacher + PRIVILEGED_PARAMS_DIM}
