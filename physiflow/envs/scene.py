"""VLA scene task: one of the nine tasks in a randomised room, with cameras and a success predicate.

Each episode synthesizes (or takes) a task motion with its instruction and metadata, lays the room out
consistently with it (:mod:`physiflow.envs.scene_layout`), and starts the robot on the motion's first
frame. Two modes:

* ``"physics"`` — actions are 29 absolute joint targets for the PD servos (a tracker drives the robot);
* ``"kinematic"`` — actions are 38-d states (root position, root 6D rotation, joints) that are set
  directly, no dynamics (kinematic replay for data generation and kinematic evaluation).

Observations: ``observation/proprio`` (proprioception history), ``observation/state`` (38-d state),
``observation/odometry`` (the robot's progress since the start, :meth:`SceneTask.odometry`),
``reference/state`` and ``reference/future`` (the episode's motion at this step and the next 10 frames,
for replay and tracking), ``instruction`` (text), ``task_id``, ``oracle/instruction`` (what a perfect intent
knows when the instruction is given: :func:`~physiflow.motion.tasks.task_oracle`'s features at the episode's start,
in its heading frame; like the reference, for evaluation only), ``success`` (evaluated at the end of the episode,
false before), ``fallen``; with pixels ``pixels/ego`` and ``pixels/exo`` (uint8, H x W x 3),
re-rendered every ``render_every`` steps (5 = 10 Hz, the rate of the VLA model).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import torch
from dm_env import specs

from physiflow.envs.base import PROPRIO_DIM, ControlConfig, G1Task
from physiflow.envs.physics import G1Physics
from physiflow.envs.randomization import NO_RANDOMIZATION, DomainRandomization
from physiflow.envs.scene_layout import (
    EGO_FOVY_DEG,
    EGO_PITCH_DEG,
    apply_layout,
    check_camera_fovy,
    check_camera_pitch,
    sample_layout,
)
from physiflow.modules.chunking import ODOMETRY_DIM, odometry
from physiflow.motion.clip import MotionClip
from physiflow.motion.synth import SynthesisError, SynthesizedMotion, check_path_wander, synthesize
from physiflow.motion.tasks import ORACLE_DIM, TASKS, evaluate_task, task_id, task_oracle
from physiflow.render import fast_renderer
from physiflow.robot.conventions import STATE_DIM, pack_state, unpack_state
from physiflow.robot.g1 import EGO_CAMERA

FUTURE_FRAMES = 10


@dataclass(frozen=True)
class SceneConfig(ControlConfig):
    """Scene task configuration."""

    scene_task: str | None = None  # one of TASKS, or None for a random task per episode
    scene: str | None = None  # "lab", "living_room", or None for random
    mode: str = "physics"  # "physics" (joint targets) or "kinematic" (38-d states, no dynamics)
    from_pixels: bool = False
    image_size: int = 224
    num_exo: int = 1
    render_every: int = 5  # control steps between renders (5 = 10 Hz)
    extra_time: float = 2.0  # seconds after the motion's end before the episode is truncated
    randomization: DomainRandomization = NO_RANDOMIZATION  # visuals are always randomised; physics optional
    # the ego camera, degrees down from the torso's horizontal and vertical field of view (None: the MJCF's mount)
    ego_pitch_deg: float | None = EGO_PITCH_DEG
    ego_fovy_deg: float | None = EGO_FOVY_DEG
    # the synthesized walks to a goal start within this many degrees of straight ahead (synthesize's
    # path_wander_deg; 0: straight ahead, the evaluation's motions); a training-data option
    path_wander_deg: float = 0.0

    def __post_init__(self):
        super().__post_init__()
        check_path_wander(self.path_wander_deg)
        if self.ego_pitch_deg is not None:
            check_camera_pitch(self.ego_pitch_deg)
        if self.ego_fovy_deg is not None:
            check_camera_fovy(self.ego_fovy_deg)
        if self.scene_task is not None and self.scene_task not in TASKS:
            raise ValueError(f"unknown scene_task {self.scene_task!r}; expected one of {list(TASKS)}")
        if self.mode not in ("physics", "kinematic"):
            raise ValueError(f"mode must be 'physics' or 'kinematic', got {self.mode!r}")

    def episode_steps(self, motion_frames: int) -> int:
        """Control steps of an episode of a motion of ``motion_frames`` frames at the control rate: the motion,
        then ``extra_time`` more before the episode is truncated."""
        return motion_frames - 1 + round(self.extra_time / self.control_dt)


class SceneTask(G1Task):
    """The nine-task scene; see the module docstring."""

    def __init__(self, config: SceneConfig, random=None, motion_source=None):
        super().__init__(config, random=random)
        self.motion_source = motion_source or self._synthesize
        self._renderer: mujoco.Renderer | None = None
        self._odometry: np.ndarray | None = None

    @property
    def simulates_dynamics(self) -> bool:
        return self.config.mode == "physics"

    def _synthesize(self, task: str, seed: int) -> SynthesizedMotion:
        return synthesize(task, seed=seed, path_wander_deg=self.config.path_wander_deg)

    # ----------------------------------------------------------------- episodes
    def _draw_motion(self, task: str, attempts: int = 10) -> SynthesizedMotion:
        """The episode's motion; a seed the synthesizer rejects (:class:`SynthesisError`) is redrawn from the
        episode's random stream, so episodes stay reproducible per env seed."""
        for _ in range(attempts - 1):
            self.episode_seed = int(self.random.randint(2**31 - 1))
            try:
                return self.motion_source(task, self.episode_seed)
            except SynthesisError:
                continue
        self.episode_seed = int(self.random.randint(2**31 - 1))
        return self.motion_source(task, self.episode_seed)

    def _set_initial_state(self, physics: G1Physics) -> None:
        cfg = self.config
        task = cfg.scene_task or TASKS[self.random.randint(len(TASKS))]
        self.motion = self._draw_motion(task)
        clip = self.motion.clip if abs(self.motion.clip.fps - 1 / cfg.control_dt) < 1e-9 else \
            self.motion.clip.resample(1 / cfg.control_dt)
        self.reference = clip
        self.layout = sample_layout(self.random, self.motion.metadata, clip.root_pos[:, :2], scene=cfg.scene,
                                    num_exo=cfg.num_exo)
        apply_layout(physics.model.ptr, self.layout)
        self.step_index = 0
        self.limit = cfg.episode_steps(clip.num_frames)
        physics.set_state(clip.qpos[0], np.zeros(physics.model.nv))
        self._qpos = [physics.data.qpos[:36].copy()]
        self.success = False
        self._images = self._odometry = None
        self._oracle = task_oracle(task, self.motion.metadata, clip.root_pos[:1], clip.heading[:1])[0]

    def action_spec(self, physics: G1Physics) -> specs.Array:
        if self.config.mode == "physics":
            return super().action_spec(physics)
        return specs.Array(shape=(STATE_DIM,), dtype=np.float64, name="action")

    def before_step(self, action, physics: G1Physics) -> None:
        self.step_index += 1
        if self.config.mode == "physics":
            super().before_step(action, physics)
            return
        state = np.asarray(action, dtype=np.float64)
        if state.shape != (STATE_DIM,) or not np.all(np.isfinite(state)):
            raise ValueError(f"action must be a finite 38-d state in kinematic mode, got shape {state.shape}")
        root, quat, joints = unpack_state(torch.tensor(state))
        physics.set_state(np.concatenate([root.numpy(), quat.numpy(), joints.numpy()]), np.zeros(physics.model.nv))

    def after_step(self, physics: G1Physics) -> None:
        super().after_step(physics)
        self._qpos.append(physics.data.qpos[:36].copy())
        if self.config.mode == "kinematic":
            physics.data.time += self.config.control_dt
        if self.step_index >= self.limit:
            self.success = self.evaluate()["success"]

    # ----------------------------------------------------------------- observations
    def observation_spec(self, physics: G1Physics):
        cfg, size = self.config, self.config.image_size
        out = {
            "observation/proprio": specs.Array((cfg.history * PROPRIO_DIM,), np.float64),
            "observation/state": specs.Array((STATE_DIM,), np.float64),
            "observation/odometry": specs.Array((ODOMETRY_DIM,), np.float64),
            "reference/state": specs.Array((STATE_DIM,), np.float64),
            "reference/future": specs.Array((FUTURE_FRAMES, STATE_DIM), np.float64),
            "instruction": specs.StringArray(()),
            "task_id": specs.Array((1,), np.int64),
            "oracle/instruction": specs.Array((ORACLE_DIM,), np.float64),
            "success": specs.Array((1,), np.bool_),
            "fallen": specs.Array((1,), np.bool_),
            "action_clipped": specs.Array((1,), np.bool_),
        }
        if cfg.from_pixels:
            out["pixels/ego"] = specs.Array((size, size, 3), np.uint8)
            out["pixels/exo"] = specs.Array((size, size, 3), np.uint8)
        return {k: v.replace(name=k) for k, v in out.items()}

    @staticmethod
    def _state(qpos: np.ndarray) -> np.ndarray:
        q = torch.tensor(qpos[:36])
        return pack_state(q[:3], q[3:7], q[7:]).numpy()

    def get_observation(self, physics: G1Physics):
        ref = self.reference
        frame = min(self.step_index, ref.num_frames - 1)
        future = np.minimum(np.arange(frame + 1, frame + 1 + FUTURE_FRAMES), ref.num_frames - 1)
        out = {
            "observation/proprio": self.proprio_history(),
            "observation/state": self._state(physics.data.qpos),
            "observation/odometry": self.odometry(),
            "reference/state": ref.state[frame],
            "reference/future": ref.state[future],
            "instruction": np.array(self.motion.instruction, dtype=object),
            "task_id": np.array([task_id(self.motion.metadata["task"])], dtype=np.int64),
            "oracle/instruction": self._oracle,
            "success": np.array([self.success]),
            "fallen": np.array([self.fallen(physics)]),
            "action_clipped": np.array([self.action_clipped]),
        }
        if self.config.from_pixels:
            out.update(self._pixels(physics))
        return out

    def _pixels(self, physics: G1Physics) -> dict[str, np.ndarray]:
        if self._images is None or self.step_index % self.config.render_every == 0:
            self._images = render_views(self, physics)
        return self._images

    def renderer(self, physics: G1Physics) -> mujoco.Renderer:
        if self._renderer is None:
            size = self.config.image_size
            self._renderer = fast_renderer(physics.model.ptr, height=size, width=size)
        return self._renderer

    def close_renderer(self) -> None:
        """Free the camera renderer (call it from the thread that rendered: its GL context lives there)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def odometry(self) -> np.ndarray:
        """The robot's progress since the episode's start, where the instruction was given: :func:`~physiflow.
        modules.chunking.odometry` (xy in the start's heading frame, heading change, time) of its trajectory at
        the views' rate (every ``render_every`` steps, as the VLA dataset samples it), updated at that rate;
        measured exactly here, as a real robot's odometry and IMU integration would estimate it."""
        if self._odometry is None or self.step_index % self.config.render_every == 0:
            qpos = torch.as_tensor(self.trajectory[:: self.config.render_every])
            states = pack_state(qpos[:, :3], qpos[:, 3:7], qpos[:, 7:])
            times = torch.arange(len(qpos), dtype=torch.float64) * self.config.render_every * self.config.control_dt
            self._odometry = odometry(states, times)[-1].numpy()
        return self._odometry

    @property
    def trajectory(self) -> np.ndarray:
        """``[T, 36]`` qpos of the robot (root position, root wxyz quaternion, joints) at each control step of
        the episode so far, from its start."""
        return np.array(self._qpos)

    def get_reward(self, physics: G1Physics) -> float:
        return float(self.success)

    def get_termination(self, physics: G1Physics):
        if self.config.mode == "physics" and self.fallen(physics):
            return 0.0
        if self.step_index >= self.limit:
            return 1.0
        return None

    def evaluate(self) -> dict:
        """The task's success predicate on the trajectory so far (plus: the robot must not have fallen)."""
        qpos = self.trajectory
        clip = MotionClip(1 / self.config.control_dt, qpos[:, :3], qpos[:, 3:7], qpos[:, 7:])
        result = evaluate_task(self.motion.metadata["task"], clip, self.motion.metadata)
        fell = bool(np.any(qpos[:, 2] < self.config.fall_height))
        return {**result, "fell": fell, "success": bool(result["success"] and not fell)}


def render_views(task: SceneTask, physics: G1Physics) -> dict[str, np.ndarray]:
    """Ego and (first) exo images of the current state, uint8 ``[H, W, 3]`` each."""
    renderer = task.renderer(physics)
    images = {}
    for key, camera in (("pixels/ego", EGO_CAMERA), ("pixels/exo", "exo0")):
        renderer.update_scene(physics.data.ptr, camera=camera)
        images[key] = renderer.render().copy()
    return images
