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
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np
import torch

from physiflow.envs.base import NUM_JOINTS, PROPRIO_DIM, ControlConfig, G1Task, heading_rotation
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
    root_lin_vel_heading: np.ndarray  # [T, 3]
    root_lin_vel_world: np.ndarray  # [T, 3]
    root_ang_vel_local: np.ndarray  # [T, 3]
    gravity_local: np.ndarray  # [T, 3]
    yaw: np.ndarray  # [T]
    body_pos: np.ndarray  # [T, 14, 3] world
    body_pos_local: np.ndarray  # [T, 14, 3] root-relative, heading frame
    root_rot: np.ndarray  # [T, 3, 3] world from reference root
    features: np.ndarray  # [T, 39] the yaw-independent part of the student's reference frame (see module doc)
    future: np.ndarray  # [T, 29 + 3 + 9] joints, root position and root rotation (flattened), for future frames

    @classmethod
    def of(cls, clip: MotionClip, fps: float) -> ReferenceTrack:
        clip = clip if abs(clip.fps - fps) < 1e-9 else clip.resample(fps)
        rot = quat_to_matrix(torch.tensor(clip.root_quat)).numpy()  # [T, 3, 3]
        ang_local = np.einsum("tji,tj->ti", rot, clip.root_ang_vel)
        features = np.concatenate([clip.qpos[:, 7:], clip.root_lin_vel_heading, ang_local, clip.qpos[:, 2:3],
                                   -rot[:, 2, :]], axis=1)
        future = np.concatenate([clip.qpos[:, 7:], clip.qpos[:, :3], rot.reshape(-1, 9)], axis=1)
        return cls(
            qpos=clip.qpos, joint_vel=clip.joint_vel, root_lin_vel_heading=clip.root_lin_vel_heading,
            root_lin_vel_world=clip.root_lin_vel, root_ang_vel_local=ang_local, gravity_local=-rot[:, 2, :],
            yaw=clip.heading, body_pos=clip.body_pos[:, KEY_INDEX], body_pos_local=clip.body_pos_heading[:, KEY_INDEX],
            root_rot=rot, features=features, future=future,
        )  # fmt: skip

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
        self._privileged = privileged_vector(self.params)
        self._key_bodies = physics._index()["bodies"][KEY_INDEX]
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

    # ----------------------------------------------------------------- per-step features
    def _features(self, physics: G1Physics) -> dict:
        """Quantities shared by observation, reward and termination, computed once per step."""
        if getattr(self, "_cache", None) is not None:
            return self._cache
        ref, f = self.reference, self.frame
        rotation = physics.pelvis_rotation()
        yaw, rz = heading_rotation(rotation)
        root = physics.root_pos()
        body = physics.data.xpos[self._key_bodies]  # [14, 3]
        local = (body - root) @ rz
        joints = physics.joint_pos()
        joint_diff = joints - ref.qpos[f, 7:]
        diffs = np.stack([local - ref.body_pos_local[f], body - ref.body_pos[f]])  # [2, 14, 3]
        squares = np.einsum("kij,kij->ki", diffs, diffs)  # [2, 14]
        errors = np.sqrt(squares).mean(axis=1)
        self._cache = {
            "yaw": yaw, "rz": rz, "rotation": rotation, "root": root, "body": body, "local": local, "joints": joints,
            "joint_error": float(np.abs(joint_diff).mean()), "joint_sq": float(joint_diff @ joint_diff) / NUM_JOINTS,
            "body_sq": float(squares[0].mean()), "body_error": float(errors[0]), "body_error_world": float(errors[1]),
            "tilt": math.acos(max(-1.0, min(1.0, float(-rotation[2] @ ref.gravity_local[f])))),
        }  # fmt: skip
        return self._cache

    def _future_frames(self, feats: dict) -> np.ndarray:
        """``[K * 38]``: per future frame, joints, root position relative to the robot and root 6D rotation
        (columns 0 and 1 of the rotation relative to the robot's heading), both in the robot's heading frame."""
        ref, rz = self.reference, feats["rz"]
        frames = ref.future[np.minimum(self.frame + self._future_offsets, len(ref) - 1)]  # [K, 41]
        rel = (frames[:, NUM_JOINTS : NUM_JOINTS + 3] - feats["root"]) @ rz
        rotation = frames[:, NUM_JOINTS + 3 :].reshape(-1, 3, 3)
        rot6d = np.einsum("ji,kjc->kci", rz, rotation[:, :, :2]).reshape(len(frames), 6)
        return np.concatenate([frames[:, :NUM_JOINTS], rel, rot6d], axis=1).reshape(-1)

    def get_observation(self, physics: G1Physics):
        feats, ref, f = self._features(physics), self.reference, self.frame
        relative_yaw = ref.yaw[f] - feats["yaw"]
        student = np.concatenate([self.proprio_history(), ref.features[f],
                                  (math.sin(relative_yaw), math.cos(relative_yaw))])
        privileged = np.concatenate([
            physics.root_lin_vel_world() @ feats["rotation"], feats["root"][2:3],
            (ref.body_pos_local[f] - feats["local"]).reshape(-1), self._future_frames(feats), self._privileged,
        ])  # fmt: skip
        metrics = np.array([feats["joint_error"], feats["body_error"], feats["body_error_world"]])
        return {"student": student, "teacher": np.concatenate([student, privileged]),
                "reference_joint_pos": ref.qpos[f, 7:].copy(), "metrics": metrics}

    def get_reward(self, physics: G1Physics) -> float:
        w, feats, ref, f = self.config.rewards, self._features(physics), self.reference, self.frame

        def kernel(term: tuple[float, float], error_sq: float) -> float:
            return term[0] * math.exp(-error_sq / (term[1] * term[1]))

        lin_vel = physics.root_lin_vel_world() @ feats["rz"] - ref.root_lin_vel_heading[f]
        ang_vel = physics.root_ang_vel_local() - ref.root_ang_vel_local[f]
        yaw_error = math.remainder(float(ref.yaw[f]) - feats["yaw"], math.tau)
        reward = (
            kernel(w.joint_pos, feats["joint_sq"]) + kernel(w.body_pos, feats["body_sq"])
            + kernel(w.root_height, float(feats["root"][2] - ref.qpos[f, 2]) ** 2)
            + kernel(w.root_orientation, feats["tilt"] ** 2) + kernel(w.root_yaw, yaw_error**2)
            + kernel(w.root_lin_vel, float(lin_vel @ lin_vel)) + kernel(w.root_ang_vel, float(ang_vel @ ang_vel))
        )  # fmt: skip
        return reward - self._penalties(physics, feats)

    def _penalties(self, physics: G1Physics, feats: dict) -> float:
        w = self.config.rewards
        previous = self._history[1][-NUM_JOINTS:] if len(self._history) > 1 else self.last_action
        delta = self.last_action - previous
        lo, hi = self._soft_limits
        q = feats["joints"]
        limit = float(np.maximum(q - hi, 0.0).sum() + np.maximum(lo - q, 0.0).sum())
        feet_vel = physics.data.cvel[self._key_bodies[FEET], 3:5]
        on_ground = feats["body"][FEET, 2] < 0.06
        slip = float(np.einsum("ij,ij->i", feet_vel, feet_vel) @ on_ground)
        return w.action_rate * float(delta @ delta) + w.joint_limit * limit + w.foot_slip * slip

    def get_termination(self, physics: G1Physics):
        feats, ref, f = self._features(physics), self.reference, self.frame
        failed = (self.fallen(physics) or abs(feats["root"][2] - ref.qpos[f, 2]) > self.config.max_height_error
                  or feats["tilt"] > self.config.max_tilt_error)
        if failed:
            self.record_episode_end(failed=True)
            return 0.0
        if self.frame >= len(ref) - 1:
            self.record_episode_end(failed=False)
            return 1.0  # the clip is over: a truncation, not a failure
        return None


def observation_sizes(config: TrackingConfig) -> dict[str, int]:
    """Lengths of the ``student`` and ``teacher`` vectors for a configuration."""
    student = config.history * PROPRIO_DIM + REFERENCE_DIM
    teacher = student + 3 + 1 + 3 * len(KEY_BODIES) + FUTURE_FRAME_DIM * len(config.future_steps)
    return {"student": student, "teacher": teacher + PRIVILEGED_PARAMS_DIM}
