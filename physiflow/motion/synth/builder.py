"""Whole-body motion builder: footstep gaits, turning, sitting, standing up and arm raising for the G1.

A :class:`MotionBuilder` keeps task-space targets per frame (pelvis pose, both feet, upper-body joints)
and appends *segments* that each start and end at rest with both feet on the ground; :meth:`build`
solves the legs by inverse kinematics and returns a :class:`~physiflow.motion.MotionClip` at 50 Hz.

Gait model: a footstep plan along the requested path (alternating feet, bounded stride and turn per
step), minimum-jerk swing trajectories with a sinusoidal clearance profile, stance feet fixed on the
ground (no sliding), and a pelvis that follows the footstep centres with a lateral sway toward the
stance foot, smoothed with a Gaussian kernel; arms swing opposite to the legs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from physiflow.motion.clip import MotionClip
from physiflow.motion.kinematics import PELVIS_SEAT_OFFSET, shared_model
from physiflow.motion.synth.ik import LegIK
from physiflow.robot.conventions import quat_mul, yaw_to_quat
from physiflow.robot.g1 import G1_JOINT_NAMES, stand_qpos

FPS = 50.0
SEAT_TRANSFER_BACK = 0.12
"""How far (m) the seated pelvis is behind the feet centre while the weight moves between the seat and the feet:
from the relaxed seated pose (:func:`seat_back_offset`) the centre of mass would be behind the heels, a motion no
controller can follow, so the feet step back first (standing up) or forward after (sitting down)."""
SEAT_TRANSFER_LEAN = 0.6
"""Pelvis pitch (rad, forward) when the weight leaves or reaches the seat."""
SEATED_PITCH = 0.1
"""Pelvis pitch (rad) when seated upright."""
SEATED_STEP_CLEARANCE = 0.03
"""Apex height (m) of a foot stepping while seated."""
FOOT_Z = 0.035
"""Height of the ankle-roll link origin above the ground when the foot is flat (sole at z = 0)."""
UPPER_BODY = np.array([i for i, j in enumerate(G1_JOINT_NAMES) if not any(k in j for k in ("hip", "knee", "ankle"))])
ARM_JOINT = {name: G1_JOINT_NAMES.index(name) for name in G1_JOINT_NAMES}


@dataclass
class GaitParams:
    """Walking parameters (randomised per seed by the task generators)."""

    step_length: float = 0.22  # centre advance per footstep (m); each foot moves up to twice this
    step_time: float = 0.42  # swing duration (s)
    double_support: float = 0.12  # double-support duration before each swing (s)
    clearance: float = 0.07  # swing-foot apex height (m)
    pelvis_height: float = 0.755  # pelvis height while walking (m)
    sway: float = 0.025  # lateral pelvis sway toward the stance foot (m)
    max_turn: float = 0.4  # turn of the centre per footstep (rad)
    arm_swing: float = 0.9  # shoulder pitch per metre of fore-aft foot separation (rad/m)
    # the longest standstill (s) part of the way through each turn on the spot (0: none; a training-data habit:
    # a planner that stops mid-turn has seen how to go on); each pause lasts half of it to all of it
    turn_pause: float = 0.0


def min_jerk(s: np.ndarray) -> np.ndarray:
    """Minimum-jerk profile 10 s^3 - 15 s^4 + 6 s^5 on [0, 1]."""
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10 - 15 * s + 6 * s * s)


def gaussian_smooth(x: np.ndarray, sigma_frames: float) -> np.ndarray:
    """Gaussian smoothing along axis 0 with edge values repeated beyond both ends."""
    radius = math.ceil(3 * sigma_frames)
    kernel = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma_frames) ** 2)
    kernel /= kernel.sum()
    padded = np.concatenate([np.repeat(x[:1], radius, 0), x, np.repeat(x[-1:], radius, 0)])
    flat = padded.reshape(len(padded), -1)
    out = np.stack([np.convolve(flat[:, k], kernel, mode="valid") for k in range(flat.shape[1])], axis=1)
    return out.reshape(x.shape)


def _interp(times: np.ndarray, keys_t: list[float], keys_v: list[np.ndarray]) -> np.ndarray:
    values = np.asarray(keys_v, dtype=np.float64)
    return np.stack([np.interp(times, keys_t, values[:, k]) for k in range(values.shape[1])], axis=1)


def _offset(center: np.ndarray, side: str, half_width: float) -> np.ndarray:
    """Foot pose (x, y, yaw) of ``side`` beside a centre pose (x, y, yaw)."""
    sign = 1.0 if side == "left" else -1.0
    x, y, yaw = center
    return np.array([x - sign * half_width * math.sin(yaw), y + sign * half_width * math.cos(yaw), yaw])


class MotionBuilder:
    """Compose a G1 motion from segments; see the module docstring.

    Starts standing at ``(x, y, yaw)``, or seated on a seat of ``seated_height`` (m) with the pelvis
    ``seated_back`` (m) behind the feet centre (default: the relaxed pose, :func:`seat_back_offset`;
    :data:`SEAT_TRANSFER_BACK`: feet drawn back, ready to rise without a seated step)."""

    def __init__(self, *, x: float = 0.0, y: float = 0.0, yaw: float = 0.0, seated_height: float | None = None,
                 seated_back: float | None = None, gait: GaitParams | None = None,
                 rng: np.random.Generator | None = None):
        self.gait = gait or GaitParams()
        self.rng = rng or np.random.default_rng(0)
        stand = stand_qpos(shared_model())
        self.stand_height = float(stand[2])
        self.half_width = 0.1185
        self.upper_rest = stand[7:][UPPER_BODY].copy()
        center = np.array([x, y, yaw])
        # per-frame targets: pelvis (x, y, z, pitch, yaw), feet (x, y, lift, yaw) x 2, upper-body joints
        self._pelvis: list[np.ndarray] = []
        self._feet: list[np.ndarray] = []
        self._upper: list[np.ndarray] = []
        feet = np.stack([np.append(_offset(center, s, self.half_width), 0.0)[[0, 1, 3, 2]] for s in ("left", "right")])
        if seated_height is None:
            pelvis = np.array([x, y, self.stand_height, 0.0, yaw])
        else:
            back = seat_back_offset(seated_height) if seated_back is None else seated_back
            pelvis = self._seated_pelvis(center, seated_height, back)
        self._append(pelvis[None], feet[None], self.upper_rest[None])

    # ----------------------------------------------------------------- state
    def _append(self, pelvis: np.ndarray, feet: np.ndarray, upper: np.ndarray) -> None:
        self._pelvis.append(pelvis)
        self._feet.append(feet)
        self._upper.append(upper)

    @property
    def pelvis(self) -> np.ndarray:
        """Last pelvis target (x, y, z, pitch, yaw)."""
        return self._pelvis[-1][-1]

    @property
    def feet(self) -> np.ndarray:
        """Last feet targets ``[2, 4]`` (x, y, lift, yaw) for left, right."""
        return self._feet[-1][-1]

    @property
    def upper(self) -> np.ndarray:
        return self._upper[-1][-1]

    @property
    def pelvis_path(self) -> np.ndarray:
        """Every pelvis target so far, ``[T, 5]`` (x, y, z, pitch, yaw) at 50 Hz."""
        return np.concatenate(self._pelvis)

    @property
    def center(self) -> np.ndarray:
        """Centre pose (x, y, yaw) between the feet."""
        left, right = self.feet
        yaw = math.atan2(math.sin(left[3]) + math.sin(right[3]), math.cos(left[3]) + math.cos(right[3]))
        return np.array([(left[0] + right[0]) / 2, (left[1] + right[1]) / 2, yaw])

    @property
    def time(self) -> float:
        return (sum(len(p) for p in self._pelvis) - 1) / FPS

    def _frames(self, seconds: float) -> np.ndarray:
        n = max(1, round(seconds * FPS))
        return np.arange(1, n + 1) / FPS

    # ----------------------------------------------------------------- segments
    def idle(self, seconds: float) -> MotionBuilder:
        """Hold the current pose."""
        n = len(self._frames(seconds))
        self._append(np.repeat(self.pelvis[None], n, 0), np.repeat(self.feet[None], n, 0),
                     np.repeat(self.upper[None], n, 0))
        return self

    def turn_in_place(self, angle: float) -> MotionBuilder:
        """Turn by ``angle`` (rad, positive = left) by stepping on the spot; with ``gait.turn_pause`` the turn
        stops after a random number of its steps, closes the feet and stands still a while before it goes on."""
        if abs(angle) < 1e-6:
            return self
        steps = max(2, math.ceil(abs(angle) / self.gait.max_turn))
        if self.gait.turn_pause <= 0:
            return self._turn_steps(angle, steps)
        before = int(self.rng.integers(1, steps))
        self._turn_steps(angle * before / steps, before)
        self.idle(self.rng.uniform(0.5, 1.0) * self.gait.turn_pause)
        return self._turn_steps(angle * (steps - before) / steps, steps - before)

    def _turn_steps(self, angle: float, steps: int) -> MotionBuilder:
        """``steps`` footsteps on the spot that turn the centre by ``angle`` (rad)."""
        c0 = self.center
        centers = [np.array([c0[0], c0[1], c0[2] + angle * k / steps]) for k in range(1, steps + 1)]
        return self._footsteps(centers, first_side="left" if angle > 0 else "right")

    def step_to(self, point: np.ndarray) -> MotionBuilder:
        """Shuffle to ``point [2]`` keeping the heading: short steps (half a stride at most) in whatever direction
        it lies, as a robot corrects where a walk ended. The foot on the side the point lies to steps first."""
        c0 = self.center
        delta = np.asarray(point, dtype=np.float64) - c0[:2]
        distance = float(np.linalg.norm(delta))
        if distance < 1e-6:
            return self
        steps = max(1, math.ceil(distance / (0.5 * self.gait.step_length)))
        centers = [np.array([*(c0[:2] + delta * k / steps), c0[2]]) for k in range(1, steps + 1)]
        lateral = -math.sin(c0[2]) * delta[0] + math.cos(c0[2]) * delta[1]  # + = to the robot's left
        return self._footsteps(centers, first_side="left" if lateral >= 0 else "right")

    def walk_path(self, points: np.ndarray, *, face_path: bool = True) -> MotionBuilder:
        """Walk along the polyline ``points [P, 2]`` (starting near the current centre), ending at its end.

        With ``face_path`` the robot first turns on the spot to face the path when it would otherwise
        start walking more than 30 degrees off its heading.
        """
        points = np.asarray(points, dtype=np.float64)
        seg = np.diff(points, axis=0)
        lengths = np.linalg.norm(seg, axis=1)
        keep = np.concatenate([[True], lengths > 1e-9])
        points, seg = points[keep], np.diff(points[keep], axis=0)
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(seg, axis=1))])
        heading = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
        start_turn = _wrap(heading[0] - self.center[2])
        if face_path and abs(start_turn) > math.radians(30):
            self.turn_in_place(start_turn)
        total = arc[-1]
        total_turn = float(np.abs(np.diff(np.concatenate([[self.center[2]], heading]))).sum())
        count = max(1, math.ceil(total / self.gait.step_length), math.ceil(total_turn / self.gait.max_turn))
        s = np.arange(1, count + 1) * total / count
        yaw = np.interp(s, arc[1:], heading) if len(heading) > 1 else np.full_like(s, heading[0])
        yaw = self.center[2] + np.unwrap(np.concatenate([[0.0], _wrap(yaw - self.center[2])]))[1:]
        centers = [np.array([np.interp(v, arc, points[:, 0]), np.interp(v, arc, points[:, 1]), w])
                   for v, w in zip(s, yaw, strict=True)]
        return self._footsteps(centers, first_side=str(self.rng.choice(["left", "right"])))

    def _footsteps(self, centers: list[np.ndarray], *, first_side: str) -> MotionBuilder:
        """Execute footsteps to ``centers`` (x, y, yaw), alternating feet, then close the feet."""
        g = self.gait
        sides = ["left", "right"] if first_side == "left" else ["right", "left"]
        plan = [(sides[k % 2], _offset(c, sides[k % 2], self.half_width)) for k, c in enumerate(centers)]
        closing = sides[len(centers) % 2]
        plan.append((closing, _offset(centers[-1], closing, self.half_width)))
        prepare, settle = 0.3, 0.4
        period = g.double_support + g.step_time
        duration = prepare + len(plan) * period + settle
        t = self._frames(duration)
        feet = np.repeat(self.feet[None], len(t), 0).copy()
        feet[:, :, 2] = 0.0
        current = {"left": self.feet[0].copy(), "right": self.feet[1].copy()}
        pelvis_keys_t, pelvis_keys = [0.0, prepare], [self.center[:2], self.center[:2]]
        sway = np.zeros((len(t), 2))
        for k, (side, target) in enumerate(plan):
            i = 0 if side == "left" else 1
            t0 = prepare + k * period + g.double_support
            s = (t - t0) / g.step_time
            active = (s > 0) & (s <= 1)
            start = current[side]
            tau = min_jerk(s)
            lift = g.clearance * np.where(active, np.sin(np.pi * np.clip(s, 0, 1)) ** 2, 0.0)
            dyaw = _wrap(target[2] - start[3])
            after = t > t0
            feet[after, i, 0] = start[0] + (target[0] - start[0]) * tau[after]
            feet[after, i, 1] = start[1] + (target[1] - start[1]) * tau[after]
            feet[after, i, 3] = start[3] + dyaw * tau[after]
            feet[:, i, 2] = np.maximum(feet[:, i, 2], lift)
            current[side] = np.array([target[0], target[1], 0.0, start[3] + dyaw])
            # pelvis sways toward the stance foot during this swing
            stance = current["right" if side == "left" else "left"]
            toward = stance[:2] - (start[:2] + target[:2]) / 2
            toward /= max(np.linalg.norm(toward), 1e-9)
            bump = np.where(active, np.sin(np.pi * np.clip(s, 0, 1)), 0.0)
            sway += g.sway * bump[:, None] * toward[None, :]
            pelvis_keys_t.append(t0 + g.step_time)
            pelvis_keys.append((current["left"][:2] + current["right"][:2]) / 2)
        end = duration
        pelvis_keys_t.append(end)
        pelvis_keys.append(pelvis_keys[-1])
        xy = gaussian_smooth(_interp(t, pelvis_keys_t, pelvis_keys) + sway, 0.1 * FPS)
        yaw_start = self.pelvis[4]
        yaw_end = yaw_start + centers[-1][2] - self.center[2]  # centre yaws are continuous
        foot_yaw = np.unwrap(np.arctan2(np.sin(feet[:, :, 3]).sum(1), np.cos(feet[:, :, 3]).sum(1)))
        foot_yaw += yaw_start - foot_yaw[0]
        yaw = gaussian_smooth(foot_yaw[:, None], 0.08 * FPS)[:, 0]
        yaw += (yaw_end - yaw[-1]) * min_jerk((t - t[0]) / (t[-1] - t[0]))
        z_keys = [self.pelvis[2], g.pelvis_height, g.pelvis_height, self.stand_height]
        z = gaussian_smooth(_interp(t, [0.0, prepare, end - settle, end], [[v] for v in z_keys]), 0.1 * FPS)[:, 0]
        pelvis = np.stack([xy[:, 0], xy[:, 1], z, np.zeros_like(z), yaw], axis=1)
        self._append(pelvis, feet, self._arm_swing(pelvis, feet))
        return self

    def _arm_swing(self, pelvis: np.ndarray, feet: np.ndarray) -> np.ndarray:
        """Upper-body joints with shoulders swinging opposite to the legs."""
        cos, sin = np.cos(pelvis[:, 4]), np.sin(pelvis[:, 4])
        dx, dy = feet[:, :, 0] - pelvis[:, None, 0], feet[:, :, 1] - pelvis[:, None, 1]
        fore_aft = dx * cos[:, None] + dy * sin[:, None]
        separation = fore_aft[:, 0] - fore_aft[:, 1]  # > 0 when the left foot is ahead
        upper = np.repeat(self.upper[None], len(pelvis), 0)
        left, right = _upper_slot("left_shoulder_pitch_joint"), _upper_slot("right_shoulder_pitch_joint")
        upper[:, left] = self.upper[left] + self.gait.arm_swing * separation
        upper[:, right] = self.upper[right] - self.gait.arm_swing * separation
        return upper

    def _seated_pelvis(self, center: np.ndarray, seat_height: float, back: float) -> np.ndarray:
        """The seated pelvis target ``back`` (m) behind the feet centre ``center`` (x, y, yaw)."""
        x, y, yaw = center
        return np.array([x - back * math.cos(yaw), y - back * math.sin(yaw), seat_height + PELVIS_SEAT_OFFSET,
                         SEATED_PITCH, yaw])

    def _pelvis_transition(self, target: np.ndarray, seconds: float) -> MotionBuilder:
        t = self._frames(seconds)
        s = min_jerk(t / t[-1])
        start = self.pelvis
        target = target.copy()
        target[4] = start[4] + _wrap(target[4] - start[4])  # yaw the short way round
        pelvis = start[None] + (target - start)[None] * s[:, None]
        n = len(t)
        self._append(pelvis, np.repeat(self.feet[None], n, 0), np.repeat(self.upper[None], n, 0))
        return self

    def _step_feet_seated(self, distance: float, *, seconds_per_foot: float = 0.5) -> MotionBuilder:
        """Seated, move each foot in turn ``distance`` (m) along the heading (negative: back under the seat); no
        step (and no frames) for a distance under a millimetre."""
        if abs(distance) < 1e-3:
            return self
        yaw = self.center[2]
        shift = distance * np.array([math.cos(yaw), math.sin(yaw)])
        t = self._frames(seconds_per_foot)
        s = t / t[-1]
        n = len(t)
        for foot in range(2):
            feet = np.repeat(self.feet[None], n, 0)
            feet[:, foot, :2] += min_jerk(s)[:, None] * shift
            feet[:, foot, 2] = SEATED_STEP_CLEARANCE * np.sin(np.pi * s) ** 2
            self._append(np.repeat(self.pelvis[None], n, 0), feet, np.repeat(self.upper[None], n, 0))
        return self

    def sit_down(self, seat_height: float, *, seconds: float = 2.0) -> MotionBuilder:
        """Sit on a seat of ``seat_height`` (m) :data:`SEAT_TRANSFER_BACK` behind the feet as a person does:
        lower the pelvis onto it leaning over the feet, so that the centre of mass stays above them until the
        pelvis is on the seat (two thirds of ``seconds``), sit up, then step the feet forward to the relaxed
        seated pose (:func:`seat_back_offset`)."""
        seated = self._seated_pelvis(self.center, seat_height, SEAT_TRANSFER_BACK)
        self._pelvis_transition(np.append(seated[:3], [SEAT_TRANSFER_LEAN, seated[4]]), seconds * 2 / 3)
        self._pelvis_transition(seated, seconds / 3)
        return self._step_feet_seated(seat_back_offset(seat_height) - SEAT_TRANSFER_BACK)

    def stand_up(self, *, seconds: float = 2.0) -> MotionBuilder:
        """Rise from sitting as a person does: step the feet back to :data:`SEAT_TRANSFER_BACK` in front of the
        pelvis, lean over them (a third of ``seconds``), then rise with the centre of mass above the feet."""
        x, y, yaw = self.center
        pelvis = self.pelvis
        self._step_feet_seated(SEAT_TRANSFER_BACK - math.hypot(pelvis[0] - x, pelvis[1] - y))
        self._pelvis_transition(np.append(pelvis[:3], [SEAT_TRANSFER_LEAN, pelvis[4]]), seconds / 3)
        x, y, yaw = self.center
        return self._pelvis_transition(np.array([x, y, self.stand_height, 0.0, yaw]), seconds * 2 / 3)

    def move_arm(self, side: str, pose: dict[str, float], *, seconds: float) -> MotionBuilder:
        """Move one arm's joints (``{"shoulder_pitch": -2.7, ...}``) with a minimum-jerk profile."""
        t = self._frames(seconds)
        s = min_jerk(t / t[-1])
        target = self.upper.copy()
        for joint, value in pose.items():
            target[_upper_slot(f"{side}_{joint}_joint")] = value
        upper = self.upper[None] + (target - self.upper)[None] * s[:, None]
        n = len(t)
        self._append(np.repeat(self.pelvis[None], n, 0), np.repeat(self.feet[None], n, 0), upper)
        return self

    # ----------------------------------------------------------------- output
    def build(self, *, name: str = "synth") -> tuple[MotionClip, float]:
        """Solve leg IK frame by frame; returns the 50 Hz clip and the largest IK residual."""
        pelvis = np.concatenate(self._pelvis)
        feet = np.concatenate(self._feet)
        upper = np.concatenate(self._upper)
        pelvis_quat = quat_mul(yaw_to_quat(torch.as_tensor(pelvis[:, 4])),
                               _pitch_quat(torch.as_tensor(pelvis[:, 3]))).numpy()
        foot_quat = yaw_to_quat(torch.as_tensor(feet[:, :, 3])).numpy()
        ik = LegIK()
        q = stand_qpos(shared_model())
        joints = np.empty((len(pelvis), len(G1_JOINT_NAMES)))
        worst = 0.0
        for f in range(len(pelvis)):
            q[:3], q[3:7] = pelvis[f, :3], pelvis_quat[f]
            q[7 + UPPER_BODY] = upper[f]
            targets = {side: (np.array([feet[f, i, 0], feet[f, i, 1], FOOT_Z + feet[f, i, 2]]), foot_quat[f, i])
                       for i, side in enumerate(("left", "right"))}
            q, residual = ik.solve(q, targets)
            worst = max(worst, residual)
            joints[f] = q[7:]
        clip = MotionClip(FPS, pelvis[:, :3], pelvis_quat, joints, name=name, source=f"synthesized:{name}")
        return clip, worst


def _upper_slot(joint: str) -> int:
    return int(np.flatnonzero(G1_JOINT_NAMES.index(joint) == UPPER_BODY)[0])


def _pitch_quat(pitch: torch.Tensor) -> torch.Tensor:
    half = 0.5 * pitch
    zeros = torch.zeros_like(half)
    return torch.stack([torch.cos(half), zeros, torch.sin(half), zeros], dim=-1)


def _wrap(angle):
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def seat_back_offset(seat_height: float) -> float:
    """Horizontal distance (m) from the feet centre back to the seated pelvis for a seat height."""
    return 0.26 + 0.4 * (0.35 - seat_height)
