"""``MotionClip``: one G1 motion (root trajectory + 29 joint angles) with its derived quantities.

Stored as numpy float64 arrays; derived quantities (velocities, body poses by forward kinematics, the
38-d state, future windows) are computed on first use and cached. Quaternions are wxyz.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import torch

from physiflow.robot.conventions import (
    NUM_JOINTS,
    pack_state,
    quat_apply,
    quat_conjugate,
    quat_mul,
    quat_slerp,
    quat_to_axis_angle,
    quat_to_rot6d,
    quat_yaw,
    world_to_heading,
    yaw_to_quat,
)
from physiflow.robot.g1 import mirror_joint_positions

QUAT_NORM_TOLERANCE = 1e-2
"""Quaternions whose norm is within this of 1 are normalised; others are rejected as corrupt."""


def _t(x: np.ndarray) -> torch.Tensor:
    return torch.tensor(np.asarray(x), dtype=torch.float64)


def _n(x: torch.Tensor) -> np.ndarray:
    return x.numpy()


def check_fps(fps: object, source: str) -> float:
    """``fps`` as a positive finite float, or a ``ValueError`` naming ``source``."""
    try:
        value = float(fps)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ValueError(f"{source}: fps must be a positive number, got {fps!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise ValueError(f"{source}: fps must be a positive finite number, got {fps!r}")
    return value


def _check_array(name: str, array: np.ndarray, width: int, source: str) -> np.ndarray:
    array = np.asarray(array, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != width:
        raise ValueError(f"{source}: {name} must have shape [T, {width}], got {array.shape}")
    bad = ~np.isfinite(array)
    if bad.any():
        row, col = np.argwhere(bad)[0]
        raise ValueError(f"{source}: {name} has a non-finite value {array[row, col]} at row {row}, column {col}")
    return array


def _checked_quats(quat: np.ndarray, source: str) -> np.ndarray:
    norms = np.linalg.norm(quat, axis=1)
    bad = np.abs(norms - 1.0) > QUAT_NORM_TOLERANCE
    if bad.any():
        row = int(np.argmax(bad))
        raise ValueError(f"{source}: root quaternion at row {row} has norm {norms[row]:.4f}, not a unit quaternion")
    return quat / norms[:, None]


def angular_velocity(quat: np.ndarray, dt: float) -> np.ndarray:
    """World angular velocities ``[T, 3]`` (rad/s) of wxyz orientations ``[T, 4]`` sampled every ``dt``.

    Central differences of the relative rotation between neighbouring frames (one-sided at the ends).
    """
    q = _t(quat)
    if len(q) < 2:
        return np.zeros((len(q), 3))
    forward = _n(quat_to_axis_angle(quat_mul(q[1:], quat_conjugate(q[:-1])))) / dt  # [T-1, 3] between frames
    out = np.empty((len(q), 3))
    out[0], out[-1] = forward[0], forward[-1]
    out[1:-1] = 0.5 * (forward[1:] + forward[:-1])
    return out


def _linear_velocity(x: np.ndarray, dt: float) -> np.ndarray:
    return np.gradient(x, dt, axis=0) if len(x) > 1 else np.zeros_like(x)


@dataclass(frozen=True)
class Seat:
    """The seat a motion sits on or stands up from: the point ``(x, y)`` (m, world) where the pelvis sits (the
    chair stands :data:`~physiflow.motion.kinematics.SEAT_SETBACK` behind it), the height of its
    top (m) and the yaw the chair faces (rad)."""

    x: float
    y: float
    height: float
    yaw: float

    @classmethod
    def of_metadata(cls, metadata: dict) -> Seat:
        """The seat of a synthesized motion's metadata (``seat_position``, ``seat_height``, ``chair_yaw``)."""
        x, y = (float(v) for v in metadata["seat_position"])
        return cls(x, y, float(metadata["seat_height"]), float(metadata["chair_yaw"]))


MIRROR_SUFFIX = "_mirrored"
"""What :meth:`MotionClip.mirrored` appends to a clip's name (and removes from a mirrored one's)."""


@dataclass(frozen=True, eq=False)
class MotionClip:
    """A G1 motion sampled at ``fps``.

    Attributes:
        fps: frames per second.
        root_pos: ``[T, 3]`` pelvis position in the world (m).
        root_quat: ``[T, 4]`` pelvis orientation, wxyz unit quaternions.
        joint_pos: ``[T, 29]`` joint angles (rad) in :data:`~physiflow.robot.G1_JOINT_NAMES` order.
        name: a label (file stem, task name).
        source: where it came from (named in error messages).
        seat: the :class:`Seat` the motion sits on or stands up from (kept by ``resample``, ``slice`` and
            ``grounded``; the tracking task places a chair there).
    """

    fps: float
    root_pos: np.ndarray
    root_quat: np.ndarray
    joint_pos: np.ndarray
    name: str = ""
    source: str = "<memory>"
    seat: Seat | None = None

    def __post_init__(self):
        src = self.source
        object.__setattr__(self, "fps", check_fps(self.fps, src))
        root_pos = _check_array("root_pos", self.root_pos, 3, src)
        root_quat = _checked_quats(_check_array("root_quat", self.root_quat, 4, src), src)
        joint_pos = _check_array("joint_pos", self.joint_pos, NUM_JOINTS, src)
        if not (len(root_pos) == len(root_quat) == len(joint_pos)):
            raise ValueError(f"{src}: root_pos, root_quat and joint_pos have different lengths "
                             f"{len(root_pos)}, {len(root_quat)}, {len(joint_pos)}")
        if len(root_pos) == 0:
            raise ValueError(f"{src}: a motion clip needs at least one frame")
        for name, value in (("root_pos", root_pos), ("root_quat", root_quat), ("joint_pos", joint_pos)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    # ----------------------------------------------------------------- files (see physiflow.motion.io)
    @classmethod
    def from_csv(cls, path, *, fps: float) -> MotionClip:
        """Unitree/LAFAN1-retarget CSV: no header, 36 columns (root xyz, quaternion xyzw, 29 joints)."""
        from physiflow.motion import io

        return io.read_csv(path, fps=fps)

    @classmethod
    def from_npz(cls, path) -> MotionClip:
        """BeyondMimic/holosoma NPZ: ``fps``, ``joint_pos [T, 36]`` (qpos, wxyz), optional ``joint_names``."""
        from physiflow.motion import io

        return io.read_npz(path)

    @classmethod
    def from_pkl(cls, path) -> MotionClip:
        """GMR pickle (``fps``, ``root_pos``, ``root_rot`` xyzw, ``dof_pos``), restricted unpickler."""
        from physiflow.motion import io

        return io.read_pkl(path)

    def to_csv(self, path):
        from physiflow.motion import io

        return io.write_csv(self, path)

    def to_npz(self, path):
        from physiflow.motion import io

        return io.write_npz(self, path)

    def to_pkl(self, path):
        from physiflow.motion import io

        return io.write_pkl(self, path)

    # ----------------------------------------------------------------- basic facts
    @property
    def num_frames(self) -> int:
        return len(self.root_pos)

    @property
    def dt(self) -> float:
        return 1.0 / self.fps

    @property
    def duration(self) -> float:
        """Seconds from the first to the last frame."""
        return (self.num_frames - 1) / self.fps

    @property
    def qpos(self) -> np.ndarray:
        """MuJoCo ``qpos [T, 36]`` (root position, wxyz quaternion, joints)."""
        return np.concatenate([self.root_pos, self.root_quat, self.joint_pos], axis=1)

    # ----------------------------------------------------------------- velocities
    @functools.cached_property
    def joint_vel(self) -> np.ndarray:
        """``[T, 29]`` joint velocities (rad/s), central differences."""
        return _linear_velocity(self.joint_pos, self.dt)

    @functools.cached_property
    def root_lin_vel(self) -> np.ndarray:
        """``[T, 3]`` world linear velocity of the root (m/s)."""
        return _linear_velocity(self.root_pos, self.dt)

    @functools.cached_property
    def root_ang_vel(self) -> np.ndarray:
        """``[T, 3]`` world angular velocity of the root (rad/s)."""
        return angular_velocity(self.root_quat, self.dt)

    # ----------------------------------------------------------------- kinematics
    @functools.cached_property
    def _body_poses(self) -> tuple[np.ndarray, np.ndarray]:
        from physiflow.motion.kinematics import shared_model
        from physiflow.robot.kinematics import mujoco_forward_kinematics

        return mujoco_forward_kinematics(shared_model(), self.qpos)

    @property
    def body_pos(self) -> np.ndarray:
        """``[T, 30, 3]`` world body positions (MuJoCo forward kinematics of the built-in model)."""
        return self._body_poses[0]

    @property
    def body_quat(self) -> np.ndarray:
        """``[T, 30, 4]`` world body orientations (wxyz)."""
        return self._body_poses[1]

    @functools.cached_property
    def body_lin_vel(self) -> np.ndarray:
        """``[T, 30, 3]`` world body linear velocities (m/s)."""
        return _linear_velocity(self.body_pos, self.dt)

    @functools.cached_property
    def body_ang_vel(self) -> np.ndarray:
        """``[T, 30, 3]`` world body angular velocities (rad/s)."""
        per_body = [angular_velocity(self.body_quat[:, b], self.dt) for b in range(self.body_quat.shape[1])]
        return np.stack(per_body, axis=1)

    @functools.cached_property
    def body_pos_heading(self) -> np.ndarray:
        """``[T, 30, 3]`` body positions relative to the root, in each frame's heading frame."""
        quat = _t(self.root_quat)[:, None, :]
        return _n(world_to_heading(_t(self.body_pos), quat, _t(self.root_pos)[:, None, :]))

    @functools.cached_property
    def root_lin_vel_heading(self) -> np.ndarray:
        """``[T, 3]`` root linear velocity in the heading frame."""
        return _n(world_to_heading(_t(self.root_lin_vel), _t(self.root_quat)))

    @functools.cached_property
    def heading(self) -> np.ndarray:
        """``[T]`` yaw of the root (rad)."""
        return _n(quat_yaw(_t(self.root_quat)))

    # ----------------------------------------------------------------- states and windows
    @functools.cached_property
    def state(self) -> np.ndarray:
        """``[T, 38]`` world state: root position, root 6D rotation, joint angles."""
        return _n(pack_state(_t(self.root_pos), _t(self.root_quat), _t(self.joint_pos)))

    def future_windows(
        self, horizon: int, *, frame: str = "heading", increments: bool = False
    ) -> tuple[np.ndarray, np.ndarray]:
        """Future motion ``m_{t+1:t+H}`` for every frame t: ``(windows [T, H, 38], valid [T, H])``.

        Args:
            horizon: H, number of future frames.
            frame: ``"world"`` (states as in :attr:`state`) or ``"heading"`` (root x, y relative to frame
                t's root, rotated into its heading frame; root height absolute; orientation relative to
                frame t's heading; joints unchanged).
            increments: return ``m_{t+k} - m_{t+k-1}`` (with ``m_t`` the current frame) instead of states.

        Frames past the end of the clip are zero and marked ``False`` in ``valid``: nothing is padded
        silently.
        """
        if frame not in ("world", "heading"):
            raise ValueError(f"frame must be 'world' or 'heading', got {frame!r}")
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        steps = np.arange(self.num_frames)[:, None] + np.arange(horizon + 1)[None, :]  # [T, H+1] incl. current
        valid = steps < self.num_frames
        idx = np.minimum(steps, self.num_frames - 1)
        states = self.state[idx] if frame == "world" else self._states_in_heading_of(np.arange(self.num_frames), idx)
        if increments:
            states = np.diff(states, axis=1)
            valid = valid[:, 1:]
        else:
            states, valid = states[:, 1:], valid[:, 1:]
        return np.where(valid[..., None], states, 0.0), valid

    @functools.cached_property
    def state_heading(self) -> np.ndarray:
        """``[T, 38]`` each frame's state in its own heading frame: (0, 0, height), tilt-only 6D, joints."""
        frames = np.arange(self.num_frames)
        return self._states_in_heading_of(frames, frames[:, None])[:, 0]

    def _states_in_heading_of(self, anchors: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """States of frames ``idx [T, K]`` in the heading frames of frames ``anchors [T]``."""
        anchor_quat = _t(self.root_quat[anchors])[:, None, :]
        inv_heading = quat_conjugate(yaw_to_quat(quat_yaw(anchor_quat)))
        offset = _t(self.root_pos[idx]) - _t(self.root_pos[anchors] * np.array([1.0, 1.0, 0.0]))[:, None, :]
        pos = quat_apply(inv_heading, offset)  # x, y relative to the anchor; z stays the absolute height
        rot = quat_to_rot6d(quat_mul(inv_heading.expand(*idx.shape, 4), _t(self.root_quat[idx])))
        return np.concatenate([_n(pos), _n(rot), self.joint_pos[idx]], axis=-1)

    # ----------------------------------------------------------------- sampling and editing
    def sample(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Interpolated ``(root_pos [N, 3], root_quat [N, 4], joint_pos [N, 29])`` at ``times [N]`` (s).

        Linear for positions and joints, slerp for the root orientation. Times outside
        ``[0, duration]`` raise a ``ValueError`` (no silent clamping).
        """
        times = np.atleast_1d(np.asarray(times, dtype=np.float64))
        if times.min() < -1e-9 or times.max() > self.duration + 1e-9:
            raise ValueError(f"{self.source}: sample times must lie in [0, {self.duration:.4f}] s, "
                             f"got [{times.min():.4f}, {times.max():.4f}]")
        position = np.clip(times * self.fps, 0, self.num_frames - 1)
        lo = np.floor(position).astype(int)
        hi = np.minimum(lo + 1, self.num_frames - 1)
        w = (position - lo)[:, None]
        root_pos = (1 - w) * self.root_pos[lo] + w * self.root_pos[hi]
        joint_pos = (1 - w) * self.joint_pos[lo] + w * self.joint_pos[hi]
        root_quat = _n(quat_slerp(_t(self.root_quat[lo]), _t(self.root_quat[hi]), _t(w[:, 0])))
        return root_pos, root_quat, joint_pos

    def resample(self, fps: float) -> MotionClip:
        """The clip at ``fps`` over the same time span (last frame at or before the old last instant)."""
        fps = check_fps(fps, self.source)
        count = math.floor(self.duration * fps + 1e-6) + 1
        root_pos, root_quat, joint_pos = self.sample(np.arange(count) / fps)
        return MotionClip(fps, root_pos, root_quat, joint_pos, name=self.name, source=self.source, seat=self.seat)

    def slice(self, start: int, stop: int | None = None) -> MotionClip:
        """Frames ``[start, stop)`` as a new clip."""
        stop = self.num_frames if stop is None else stop
        if not 0 <= start < stop <= self.num_frames:
            raise ValueError(f"{self.source}: invalid frame slice [{start}, {stop}) of {self.num_frames} frames")
        return MotionClip(self.fps, self.root_pos[start:stop], self.root_quat[start:stop],
                          self.joint_pos[start:stop], name=self.name, source=self.source, seat=self.seat)

    def concatenate(self, other: MotionClip) -> MotionClip:
        """``other`` appended after this clip as recorded (same fps required)."""
        if abs(other.fps - self.fps) > 1e-9:
            raise ValueError(f"cannot concatenate clips at {self.fps} and {other.fps} fps; resample first")
        return MotionClip(self.fps, np.concatenate([self.root_pos, other.root_pos]),
                          np.concatenate([self.root_quat, other.root_quat]),
                          np.concatenate([self.joint_pos, other.joint_pos]), name=f"{self.name}+{other.name}",
                          source=self.source)

    def mirrored(self) -> MotionClip:
        """The clip's mirror image through the world's x-z plane (``y -> -y``): the robot's left and right swap
        (:func:`~physiflow.robot.g1.mirror_joint_positions`), a left turn becomes a right turn, and the seat
        moves with it. Mirroring twice gives the clip back."""
        pos = self.root_pos * np.array([1.0, -1.0, 1.0])
        quat = self.root_quat * np.array([1.0, -1.0, 1.0, -1.0])  # S R S with S = diag(1, -1, 1)
        seat = None if self.seat is None else Seat(self.seat.x, -self.seat.y, self.seat.height, -self.seat.yaw)
        name = self.name[:-len(MIRROR_SUFFIX)] if self.name.endswith(MIRROR_SUFFIX) else self.name + MIRROR_SUFFIX
        return MotionClip(self.fps, pos, quat, mirror_joint_positions(self.joint_pos), name=name, source=self.source,
                          seat=seat)

    def aligned_to(self, root_pos: np.ndarray, yaw: float) -> MotionClip:
        """This clip moved rigidly (translation in x, y and a yaw rotation) so that its first frame's
        root is at ``root_pos[:2]`` with heading ``yaw``; heights are kept."""
        turn = yaw_to_quat(_t(np.array(yaw - self.heading[0])))
        offset = self.root_pos - self.root_pos[0] * np.array([1.0, 1.0, 0.0])
        pos = _n(quat_apply(turn, _t(offset)))
        pos[:, :2] += np.asarray(root_pos, dtype=np.float64)[:2]
        quat = _n(quat_mul(turn.expand(self.num_frames, 4), _t(self.root_quat)))
        return MotionClip(self.fps, pos, quat, self.joint_pos, name=self.name, source=self.source)

    def blend(self, other: MotionClip, transition_frames: int) -> MotionClip:
        """This clip followed by ``other``, cross-faded over ``transition_frames`` frames.

        ``other`` is first aligned to start where the transition starts (position and heading); the
        overlap is blended with smoothstep weights (linear for positions and joints, slerp for the
        root orientation). Length: ``len(self) + len(other) - transition_frames``.
        """
        n = transition_frames
        if not 1 <= n <= min(self.num_frames, other.num_frames):
            raise ValueError(f"transition_frames must be in [1, {min(self.num_frames, other.num_frames)}], got {n}")
        if abs(other.fps - self.fps) > 1e-9:
            raise ValueError(f"cannot blend clips at {self.fps} and {other.fps} fps; resample first")
        start = self.num_frames - n
        other = other.aligned_to(self.root_pos[start], float(self.heading[start]))
        s = np.linspace(0.0, 1.0, n)
        w = (s * s * (3 - 2 * s))[:, None]
        a, b = self.slice(start), other.slice(0, n)
        root_pos = (1 - w) * a.root_pos + w * b.root_pos
        joint_pos = (1 - w) * a.joint_pos + w * b.joint_pos
        root_quat = _n(quat_slerp(_t(a.root_quat), _t(b.root_quat), _t(w[:, 0])))
        return MotionClip(
            self.fps,
            np.concatenate([self.root_pos[:start], root_pos, other.root_pos[n:]]),
            np.concatenate([self.root_quat[:start], root_quat, other.root_quat[n:]]),
            np.concatenate([self.joint_pos[:start], joint_pos, other.joint_pos[n:]]),
            name=f"{self.name}~{other.name}", source=self.source,
        )

    @functools.cached_property
    def sole_points(self) -> np.ndarray:
        """``[T, 2, 4, 3]`` world positions of the four sole corners of the left and right foot."""
        from physiflow.motion.kinematics import sole_points

        return sole_points(self.body_pos, self.body_quat)

    def grounded(self, *, window_seconds: float | None = None) -> MotionClip:
        """The clip shifted vertically so that its feet meet the floor.

        Retargeted data often floats or sinks by a centimetre or two relative to our feet; this is the explicit
        fix (nothing is shifted on load). By default one shift for the whole clip puts its lowest sole point at
        z = 0. With ``window_seconds`` the shift follows the clip: at each frame, the lowest sole point within
        ``window_seconds`` around it (smoothed over half that) goes to z = 0, so that a clip whose height
        drifts touches the floor throughout (its supporting foot is grounded in every phase).
        """
        lowest = self.sole_points[..., 2].min(axis=(1, 2))  # [T]
        if window_seconds is None:
            lift = np.full(self.num_frames, -float(lowest.min()))
        else:
            if not window_seconds > 0:
                raise ValueError(f"window_seconds must be positive, got {window_seconds!r}")
            half = max(1, round(window_seconds * self.fps / 2))
            padded = np.pad(lowest, half, mode="edge")
            floor = np.lib.stride_tricks.sliding_window_view(padded, 2 * half + 1).min(axis=1)
            smooth = max(1, half // 2)  # over half the window: no steps in the root height, little lag
            kernel = np.ones(2 * smooth + 1) / (2 * smooth + 1)
            lift = -np.convolve(np.pad(floor, smooth, mode="edge"), kernel, mode="valid")
        root_pos = self.root_pos + np.stack([np.zeros_like(lift), np.zeros_like(lift), lift], axis=1)
        return MotionClip(self.fps, root_pos, self.root_quat, self.joint_pos, name=self.name, source=self.source,
                          seat=self.seat)
