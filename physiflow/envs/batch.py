"""Batches of G1 simulations: N MuJoCo models stepped together, and the control side of N envs as tensors.

:class:`PhysicsBatch` holds one ``(MjModel, MjData)`` pair per env (each env has its own model, so domain
randomisation can write per-env fields), steps them on worker threads (``mj_step`` releases the GIL, so
two cores step two envs at once) and copies the state the tasks read into ``[N, ...]`` arrays once per
control step. :class:`ControlBatch` is what every G1 task does around the physics: action delay, pushes
and the proprioception history, for N envs at once as ``[N, ...]`` tensors. A single dm_control task runs
both as a batch of one, so that an env behaves the same alone and in a batch.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor

import mujoco
import numpy as np
import torch

from physiflow.envs.config import NUM_JOINTS, PROPRIO_DIM, ControlConfig
from physiflow.envs.physics import G1Indices
from physiflow.envs.randomization import NominalModel, apply_randomization
from physiflow.envs.scene_layout import place_seat
from physiflow.motion.clip import Seat
from physiflow.robot.g1 import G1_BODY_NAMES

_NOISE_SCALE = np.concatenate([np.full(3, 20.0), np.full(3, 5.0), np.ones(NUM_JOINTS), np.full(NUM_JOINTS, 50.0),
                               np.zeros(NUM_JOINTS)])  # fmt: skip  # per proprioception entry, times the noise std


class PhysicsBatch:
    """N G1 simulations stepped together; the state the tasks read, as ``[N, ...]`` arrays.

    Args:
        models, datas: one each per env (the robot's free joint first: ``qpos[0:7]``, ``qvel[0:6]``).
        substeps: physics steps per control step.
        bodies: model body ids whose world positions :meth:`read` returns (``body_pos [N, K, 3]``).
        feet: body ids whose horizontal velocities :meth:`read` returns (``feet_vel [N, F, 2]``).
        anchor: a body id whose rotation is read too (``anchor_rotation [N, 3, 3]``; default: the pelvis).
        num_threads: worker threads stepping the batch (default ``min(N, os.cpu_count())``); env ``i``
            always steps on thread ``i % num_threads``, the calling thread being one of them.

    A control step runs MuJoCo as dm_control's ``Physics.step`` does (``mj_step2``, ``mj_step`` for the
    remaining substeps, ``mj_step1``), so that positions and velocities are up to date in the state read,
    and an env steps exactly as it would in a dm_control environment. MuJoCo resets the data of a
    simulation whose state or acceleration became invalid (the warnings dm_control raises ``PhysicsError``
    on), which sets its clock back: a step that does not advance an env's time by ``substeps`` timesteps
    diverged.
    """

    def __init__(self, models: Sequence[mujoco.MjModel], datas: Sequence[mujoco.MjData], *, substeps: int,
                 bodies: np.ndarray, feet: np.ndarray, anchor: int | None = None, num_threads: int | None = None):
        if len(models) != len(datas) or not models:
            raise ValueError(f"PhysicsBatch needs one data per model, got {len(models)} models, {len(datas)} datas")
        if substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        self.models, self.datas, self.substeps = list(models), list(datas), substeps
        self.index = G1Indices.of(self.models[0])
        self.bodies, self.feet = np.asarray(bodies), np.asarray(feet)
        self.anchor = self.index.pelvis if anchor is None else int(anchor)
        self._nominal = [NominalModel.of(m) for m in self.models]
        n = len(self.models)
        threads = min(n, os.cpu_count() or 1) if num_threads is None else num_threads
        if threads < 1:
            raise ValueError(f"num_threads must be >= 1, got {threads}")
        self._groups = [np.arange(w, n, threads) for w in range(threads)]
        self._workers = [ThreadPoolExecutor(1) for _ in range(threads - 1)]
        self._closed = False
        self.state = {"qpos": np.zeros((n, 7 + NUM_JOINTS)), "qvel": np.zeros((n, 6 + NUM_JOINTS)),
                      "body_pos": np.zeros((n, len(self.bodies), 3)), "pelvis_rotation": np.zeros((n, 3, 3)),
                      "anchor_rotation": np.zeros((n, 3, 3)),
                      "feet_vel": np.zeros((n, len(self.feet), 2)), "time": np.zeros(n)}  # fmt: skip
        self._targets = np.zeros((n, NUM_JOINTS))
        self._timestep = np.array([m.opt.timestep for m in self.models])
        self._joint_qpos = np.concatenate([np.arange(7), np.arange(self.models[0].nq)[self.index.qpos]])
        self._joint_qvel = np.concatenate([np.arange(6), np.arange(self.models[0].nv)[self.index.qvel]])
        for i in range(n):
            self._read(i)

    def __len__(self) -> int:
        return len(self.models)

    # ----------------------------------------------------------------- per env
    def _read(self, i: int) -> None:
        d, s = self.datas[i], self.state
        s["qpos"][i] = d.qpos[self._joint_qpos]
        s["qvel"][i] = d.qvel[self._joint_qvel]
        s["body_pos"][i] = d.xpos[self.bodies]
        s["pelvis_rotation"][i] = d.xmat[self.index.pelvis].reshape(3, 3)
        s["anchor_rotation"][i] = d.xmat[self.anchor].reshape(3, 3)
        s["feet_vel"][i] = d.cvel[self.feet, 3:5]
        s["time"][i] = d.time

    def _step_one(self, i: int) -> None:
        m, d = self.models[i], self.datas[i]
        d.ctrl[self.index.actuators] = self._targets[i]
        mujoco.mj_step2(m, d)
        if self.substeps > 1:
            mujoco.mj_step(m, d, self.substeps - 1)
        mujoco.mj_step1(m, d)
        self._read(i)

    def _on_threads(self, fn, rows: np.ndarray) -> None:
        """``fn(i)`` for each row, row ``i`` on thread ``i % num_threads`` (the calling thread is thread 0)."""
        if self._closed:
            raise RuntimeError("this PhysicsBatch was closed (its env was closed): build a new env")
        if len(rows) == len(self):
            groups = self._groups
        else:
            chosen = np.zeros(len(self), dtype=bool)
            chosen[rows] = True
            groups = [g[chosen[g]] for g in self._groups]
        futures = [w.submit(lambda g: [fn(i) for i in g], g)
                   for w, g in zip(self._workers, groups[1:], strict=True) if len(g)]
        for i in groups[0]:
            fn(i)
        for future in futures:
            future.result()

    # ----------------------------------------------------------------- batch
    def step(self, targets, rows: np.ndarray | None = None) -> np.ndarray:
        """Hold the PD targets ``[N, 29]`` (a tensor or an array) for one control step of the envs ``rows``
        (default: all); returns which envs diverged (``[N]`` bool: a MuJoCo instability warning, non-finite
        state or, see :meth:`too_fast`, speeds above a limit)."""
        stepping = np.ones(len(self), dtype=bool) if rows is None else np.isin(np.arange(len(self)), rows)
        rows = np.arange(len(self)) if rows is None else np.asarray(rows)
        self._targets[rows] = np.asarray(torch.as_tensor(targets).cpu())[rows]
        s = self.state
        expected = s["time"] + self.substeps * self._timestep
        self._on_threads(self._step_one, rows)
        reset_by_mujoco = (np.abs(s["time"] - expected) > 0.5 * self._timestep) & stepping
        return reset_by_mujoco | ~np.isfinite(s["qpos"]).all(axis=1) | ~np.isfinite(s["qvel"]).all(axis=1)

    def too_fast(self, max_speed: float) -> np.ndarray:
        """``[N]``: envs with a root or joint speed at or above ``max_speed`` (m/s, rad/s)."""
        return ~(np.abs(self.state["qvel"]) < max_speed).all(axis=1)

    def kick(self, rows: np.ndarray, velocity: np.ndarray) -> None:
        """Add ``velocity [len(rows), 2]`` to the root's horizontal velocity of the envs ``rows`` (a push)."""
        for i, dv in zip(rows, velocity, strict=True):
            self.datas[i].qvel[0:2] += dv

    def apply_pelvis_wrench(self, wrench) -> None:
        """Hold the world force and torque ``[N, 6]`` (a tensor or an array) on every env's pelvis until the next
        call (MuJoCo's ``xfrc_applied``; a reset clears it)."""
        wrench = np.asarray(torch.as_tensor(wrench).cpu())
        if wrench.shape != (len(self), 6):
            raise ValueError(f"wrench must have shape [{len(self)}, 6], got {tuple(wrench.shape)}")
        for d, w in zip(self.datas, wrench, strict=True):
            d.xfrc_applied[self.index.pelvis] = w

    def set_targets(self, rows: np.ndarray, targets: np.ndarray) -> None:
        """PD targets ``[len(rows), 29]`` of the envs ``rows`` at the start of an episode; then, as dm_control's
        ``reset_context`` ends, the forward dynamics without actuation (the first step starts from its
        constraint solution, so an episode here matches its dm_control twin step for step)."""
        actuation = int(mujoco.mjtDisableBit.mjDSBL_ACTUATION)
        for i, target in zip(rows, targets, strict=True):
            m, d = self.models[i], self.datas[i]
            self._targets[i] = target
            d.ctrl[self.index.actuators] = target
            m.opt.disableflags |= actuation
            mujoco.mj_forward(m, d)
            m.opt.disableflags &= ~actuation

    def randomize(self, rows: np.ndarray, params: Sequence[dict[str, np.ndarray]]) -> None:
        """Write one episode's domain randomisation into each model of ``rows`` (from its nominal values)."""
        for i, p in zip(rows, params, strict=True):
            apply_randomization(self.models[i], self._nominal[i], p)

    def reset(self, rows: np.ndarray, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """Start the envs ``rows`` at the robot states ``qpos [k, 36]``, ``qvel [k, 35]`` (time 0)."""
        for i, q, v in zip(rows, qpos, qvel, strict=True):
            m, d = self.models[i], self.datas[i]
            mujoco.mj_resetData(m, d)
            d.qpos[self._joint_qpos], d.qvel[self._joint_qvel] = q, v
            mujoco.mj_forward(m, d)
            self._read(i)

    def refresh(self, rows: np.ndarray) -> None:
        """Re-read the state of ``rows`` (after something else changed their data)."""
        for i in rows:
            self._read(i)

    def joint_ranges(self) -> tuple[np.ndarray, np.ndarray]:
        """The 29 joints' ranges ``(low [29], high [29])`` (rad)."""
        return joint_ranges(self.models[0])

    def soft_joint_limits(self, margin: float = 0.025) -> tuple[np.ndarray, np.ndarray]:
        """Joint ranges ``(low [29], high [29])`` shrunk by ``margin`` of their width at each end."""
        return soft_joint_limits(self.models[0], margin)

    def place_seats(self, rows: np.ndarray, seats: Sequence[Seat | None]) -> None:
        """Put the chair of each env of ``rows`` at its seat (``None``: hidden)."""
        for i, seat in zip(rows, seats, strict=True):
            place_seat(self.models[i], seat)

    def close(self) -> None:
        """Stop the worker threads; the batch cannot step afterwards."""
        for worker in self._workers:
            worker.shutdown()
        self._closed = True


def joint_ranges(model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    """The G1's 29 joint ranges in ``model`` ``(low [29], high [29])`` (rad)."""
    joints = np.array([model.dof_jntid[a] for a in np.arange(model.nv)[G1Indices.of(model).qvel]])
    lo, hi = model.jnt_range[joints].T
    return lo.copy(), hi.copy()


def soft_joint_limits(model: mujoco.MjModel, margin: float = 0.025) -> tuple[np.ndarray, np.ndarray]:
    """:func:`joint_ranges` shrunk by ``margin`` of their width at each end."""
    lo, hi = joint_ranges(model)
    return lo + margin * (hi - lo), hi - margin * (hi - lo)


class ControlBatch:
    """Action delay, pushes and proprioception of N G1 envs (``[N, ...]`` tensors on ``device``).

    Each env draws its randomness (domain randomisation, noise, pushes) from its own ``RandomState`` in
    ``randoms``, so an env does the same in a batch as alone. A proprioception frame (93) is the gyro (3),
    gravity in the pelvis frame (3), joint positions, joint velocities and the last action (29 each),
    with Gaussian noise of ``observation_noise`` times a per-entry scale.
    """

    def __init__(self, config: ControlConfig, randoms: Sequence[np.random.RandomState], *,
                 device: str | torch.device = "cpu"):
        n = len(randoms)
        self.config, self.randoms, self.device = config, list(randoms), torch.device(device)
        max_delay = config.randomization.action_delay_steps[1]
        self.delay = torch.zeros(n, dtype=torch.long, device=self.device)
        self.pending = torch.zeros(n, max_delay, NUM_JOINTS, dtype=torch.float64, device=self.device)
        self.last_action = torch.zeros(n, NUM_JOINTS, dtype=torch.float64, device=self.device)
        self.previous_action = torch.zeros_like(self.last_action)
        self.history = torch.zeros(n, config.history, PROPRIO_DIM, dtype=torch.float64, device=self.device)
        self.next_push = np.zeros(n)
        self.params: list[dict[str, np.ndarray]] = [{} for _ in range(n)]
        self._scale = torch.as_tensor(_NOISE_SCALE, device=self.device)

    def sample_randomization(self, rows: np.ndarray) -> list[dict[str, np.ndarray]]:
        """Draw the next episode's physical parameters of each env in ``rows`` (kept in ``params``)."""
        for i in rows:
            self.params[i] = self.config.randomization.sample(self.randoms[i], NUM_JOINTS, len(G1_BODY_NAMES))
        return [self.params[i] for i in rows]

    def start(self, rows: np.ndarray, state: dict[str, torch.Tensor]) -> torch.Tensor:
        """Begin the episodes of ``rows`` in ``state`` (from :meth:`PhysicsBatch.read`): no action yet, the
        history filled with the first frame, the first push scheduled. Returns their PD targets ``[k, 29]``
        (the joints where they are)."""
        rows_t = torch.as_tensor(rows, device=self.device)
        joints = state["qpos"][rows_t, 7:]
        self.delay[rows_t] = torch.as_tensor([int(self.params[i]["action_delay"][0]) for i in rows], device=self.device)
        self.pending[rows_t] = joints[:, None]
        self.last_action[rows_t] = 0.0
        self.previous_action[rows_t] = 0.0
        frames = self._frames({k: v[rows_t] for k, v in state.items()}, rows, self.last_action[rows_t])
        self.history[rows_t] = frames[:, None]
        for i, t in zip(rows, state["time"][rows_t].tolist(), strict=True):
            self.next_push[i] = t + self._push_gap(i)
        return joints

    def _push_gap(self, i: int) -> float:
        return float(self.randoms[i].uniform(*self.config.randomization.push_interval_s))

    def act(self, targets: torch.Tensor, action: torch.Tensor, time: np.ndarray,
            rows: np.ndarray | None = None) -> tuple[torch.Tensor, np.ndarray, np.ndarray]:
        """Record ``action [N, 29]`` and delay its PD ``targets [N, 29]`` by each env's action delay.

        Returns the targets to hold now ``[N, 29]``, and the envs pushed now with their root velocity
        changes ``[k, 2]`` (a push every 2-4 s of each env's ``time [N]``). ``rows``: the envs that step
        (default: all); the others keep their state."""
        line = torch.cat([targets[:, None], self.pending], dim=1)  # [N, 1 + max_delay, 29], newest first
        applied = line[torch.arange(len(line), device=self.device), self.delay]
        if rows is None:
            rows = np.arange(len(self.randoms))
            self.pending = line[:, : self.pending.shape[1]]
            self.previous_action, self.last_action = self.last_action, action
        else:
            rows_t = torch.as_tensor(rows, device=self.device)
            self.pending[rows_t] = line[rows_t, : self.pending.shape[1]]
            self.previous_action[rows_t] = self.last_action[rows_t]
            self.last_action[rows_t] = action[rows_t]
        return applied, *self._pushes(rows, time)

    def _pushes(self, rows: np.ndarray, time: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        speed = self.config.randomization.push_velocity
        pushed = [i for i in rows if speed > 0 and time[i] >= self.next_push[i]]
        kicks = np.zeros((len(pushed), 2))
        for k, i in enumerate(pushed):
            angle = self.randoms[i].uniform(0, 2 * math.pi)
            kicks[k] = self.randoms[i].uniform(0, speed) * np.array([math.cos(angle), math.sin(angle)])
            self.next_push[i] = time[i] + self._push_gap(i)
        return np.asarray(pushed, dtype=int), kicks

    def record(self, state: dict[str, torch.Tensor], rows: np.ndarray | None = None) -> None:
        """Push the proprioception frame of ``state`` onto the history of ``rows`` (default: all)."""
        rows = np.arange(len(self.randoms)) if rows is None else np.asarray(rows)
        if len(rows) == len(self.randoms):
            frames = self._frames(state, rows, self.last_action)
            self.history = torch.cat([frames[:, None], self.history[:, :-1]], dim=1)
            return
        rows_t = torch.as_tensor(rows, device=self.device)
        frames = self._frames({k: v[rows_t] for k, v in state.items()}, rows, self.last_action[rows_t])
        self.history[rows_t] = torch.cat([frames[:, None], self.history[rows_t, :-1]], dim=1)

    def _frames(self, state: dict[str, torch.Tensor], rows: np.ndarray, last_action: torch.Tensor) -> torch.Tensor:
        """Proprioception frames ``[k, 93]`` of the envs ``rows`` (``state`` holds their rows only)."""
        gravity = -state["pelvis_rotation"][:, 2]  # world -z in the pelvis frame: R^T @ (0, 0, -1)
        frame = torch.cat([state["qvel"][:, 3:6], gravity, state["qpos"][:, 7:], state["qvel"][:, 6:], last_action],
                          dim=1)
        noise = self.config.randomization.observation_noise
        if noise > 0:
            draws = np.stack([self.randoms[i].standard_normal(PROPRIO_DIM) for i in rows])
            frame = frame + noise * self._scale * torch.as_tensor(draws, device=self.device)
        return frame

    def proprio(self) -> torch.Tensor:
        """The stacked history ``[N, history * 93]``, newest frame first."""
        return self.history.reshape(len(self.history), -1)
