"""``TrackingEnv``: the motion-tracking task for N G1s as one batch-locked TorchRL env.

Per control step: the actions of all N envs become PD targets in one torch pass
(:class:`~physiflow.envs.tracking.TrackingBatch`, :class:`~physiflow.envs.batch.ControlBatch`), the N
simulations step on worker threads with the GIL released (:class:`~physiflow.envs.batch.PhysicsBatch`),
their state is copied in once, and observations, reward terms, terminations and truncations are computed
for the batch at once. Each env does what the dm_control env of the same seed
(``make_dm_env("tracking", seed=seed + i)``) does, step for step.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import mujoco
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from physiflow.envs.batch import ControlBatch, PhysicsBatch
from physiflow.envs.config import NUM_JOINTS, action_bounds
from physiflow.envs.physics import G1Indices
from physiflow.envs.tracking import METRICS, TrackingBatch, TrackingConfig, observation_sizes, tracking_bodies
from physiflow.motion.library import MotionLibrary

OBSERVATIONS = ("student", "teacher", "reference_joint_pos")


class TrackingEnv(EnvBase):
    """Batch-locked TorchRL env of ``len(models)`` tracking envs; see the module docstring.

    Keys: ``("observation", "student" | "teacher" | "reference_joint_pos")``, ``("metrics", name)`` and
    ``("reward_terms", name)`` (``[N, 1]`` each), ``"diverged"``, ``"action_clipped"``; actions ``[N, 29]``
    (residual on the reference by default, see :class:`TrackingConfig`; bounded, see
    :func:`~physiflow.envs.config.action_bounds`). Partial resets follow TorchRL's ``"_reset"`` mask, partial
    steps its ``"_step"`` mask (the other envs keep their last outputs). A ``"clip_id"`` entry ``[N, 1]`` in
    the reset tensordict starts those clips of the library from their first frame instead of drawing.
    Use :func:`physiflow.envs.make_env` to build one.

    Args:
        models: one compiled G1 model per env (with PD servos, at ``config.timestep``); the warp backend
            builds its worlds from the first.
        library: the motions, shared by the batch (adaptive sampling).
        config: the task configuration.
        seed: env ``i`` draws from ``RandomState(seed + i)``.
        device: where the task's tensors and the outputs live.
        num_threads: threads stepping the physics (default: ``min(N, os.cpu_count())``; C MuJoCo only).
        backend: ``"mujoco"`` (a :class:`~physiflow.envs.batch.PhysicsBatch`: one C MuJoCo model and data per
            env, stepped on threads) or ``"warp"`` (a :class:`~physiflow.envs.warp_batch.WarpPhysicsBatch`: one
            MuJoCo Warp model and data with ``nworld = N`` on ``device``; the ``warp`` extra).
        assist_scale: a 0-d tensor that holds :attr:`assist_scale` (default: a new one at 0); a trainer whose
            collector runs the env in another process passes one in shared memory and sets it from its own.
    """

    def __init__(self, models: Sequence[mujoco.MjModel], library: MotionLibrary, config: TrackingConfig, *,
                 seed: int = 0, device: str | torch.device = "cpu", num_threads: int | None = None,
                 backend: str = "mujoco", assist_scale: torch.Tensor | None = None):
        super().__init__(device=device, batch_size=torch.Size([len(models)]))
        self.config = config
        self.randoms = [np.random.RandomState(seed + i) for i in range(len(models))]
        bodies = tracking_bodies(G1Indices.of(models[0]))
        if backend == "mujoco":
            self.physics = PhysicsBatch(models, [mujoco.MjData(m) for m in models], substeps=config.substeps,
                                        num_threads=num_threads, **bodies)
        elif backend == "warp":
            from physiflow.envs.warp_batch import WarpPhysicsBatch

            self.physics = WarpPhysicsBatch(models[0], len(models), substeps=config.substeps, device=self.device,
                                            **bodies)
        else:
            raise ValueError(f"backend must be 'mujoco' or 'warp', got {backend!r}")
        self.backend = backend
        self.control = ControlBatch(config, self.randoms, device=self.device)
        self.tracking = TrackingBatch(library, config, self.randoms, soft_limits=self.physics.soft_joint_limits(),
                                      device=self.device)
        self._make_specs()
        self._last: TensorDict | None = None
        self._flags = torch.zeros(len(models), 2, 1, dtype=torch.bool, device=self.device)  # terminated, truncated
        self._assist = torch.zeros((), dtype=torch.float64) if assist_scale is None else assist_scale
        self._assisted = False
        self.assist_scale = float(self._assist)  # checked
        self.last_outputs = None  # the TrackingStep (float64) of the last step or reset, before divergence handling

    @property
    def library(self) -> MotionLibrary:
        return self.tracking.library

    @property
    def assist_scale(self) -> float:
        """How much of :class:`~physiflow.envs.tracking.PelvisAssist`'s wrench pulls the pelvis toward the
        reference on clips with a seat, in [0, 1]: 0 (the default, and the deployed task) applies none. A
        training aid that a trainer anneals to 0 (``TrackerTrainConfig.assist_frames``); C MuJoCo only."""
        return float(self._assist)

    @assist_scale.setter
    def assist_scale(self, scale: float) -> None:
        if not 0.0 <= scale <= 1.0:
            raise ValueError(f"assist_scale must lie in [0, 1], got {scale!r}")
        if scale > 0 and self.backend != "mujoco":
            raise ValueError(f"assist_scale > 0 needs the 'mujoco' backend, this env runs on {self.backend!r}")
        self._assist.fill_(float(scale))

    def _make_specs(self) -> None:
        n, sizes = self.batch_size, observation_sizes(self.config)
        sizes["reference_joint_pos"] = NUM_JOINTS

        def vector(size):
            return Unbounded(shape=(*n, size), dtype=torch.float32, device=self.device)

        flag = Categorical(2, shape=(*n, 1), dtype=torch.bool, device=self.device)
        self.observation_spec = Composite(
            observation=Composite({k: vector(sizes[k]) for k in OBSERVATIONS}, shape=n, device=self.device),
            metrics=Composite({k: vector(1) for k in METRICS}, shape=n, device=self.device),
            reward_terms=Composite({f: vector(1) for f in self._term_names()}, shape=n, device=self.device),
            diverged=flag.clone(), action_clipped=flag.clone(), shape=n, device=self.device,
        )  # fmt: skip
        low, high = (torch.as_tensor(b, dtype=torch.float32, device=self.device)
                     for b in action_bounds(self.config, *self.physics.joint_ranges()))
        self.action_spec = Bounded(low.expand(*n, -1), high.expand(*n, -1), shape=(*n, NUM_JOINTS),
                                   dtype=torch.float32, device=self.device)
        self._low, self._high = low.double(), high.double()
        self.reward_spec = vector(1)
        self.done_spec = Composite(done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(), shape=n,
                                   device=self.device)

    def _term_names(self) -> list[str]:
        return [f.name for f in dataclasses.fields(self.config.rewards)]

    # ----------------------------------------------------------------- helpers
    def _state(self) -> dict[str, torch.Tensor]:
        return {k: torch.as_tensor(v).to(self.device) for k, v in self.physics.state.items()}

    def _times(self) -> np.ndarray:
        """Each env's simulation time ``[N]`` (s)."""
        return np.asarray(torch.as_tensor(self.physics.state["time"]).cpu())

    def _outputs(self, rows: torch.Tensor | None = None) -> tuple[TensorDict, torch.Tensor, object]:
        step = self.last_outputs = self.tracking.outputs(self._state(), self.control, rows)
        k = len(step.reward)
        scalars = torch.cat([step.metrics, torch.stack(list(step.terms.values()), dim=1)], dim=1).float()
        terms = {name: scalars[:, len(METRICS) + i, None] for i, name in enumerate(step.terms)}
        td = TensorDict({
            "observation": {name: step.observation[name].float() for name in OBSERVATIONS},
            "metrics": {name: scalars[:, i, None] for i, name in enumerate(METRICS)},
            "reward_terms": terms,
            "diverged": torch.zeros(k, 1, dtype=torch.bool, device=self.device),
            "action_clipped": torch.zeros(k, 1, dtype=torch.bool, device=self.device),
        }, batch_size=[k], device=self.device)  # fmt: skip
        return td, step.reward, step

    # ----------------------------------------------------------------- EnvBase
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict["_reset"].reshape(-1).cpu().numpy()
        rows = np.arange(self.batch_size[0]) if mask is None or self._last is None else np.flatnonzero(mask)
        params = self.control.sample_randomization(rows)
        self.physics.randomize(rows, params)
        clip_ids = None
        if tensordict is not None and "clip_id" in tensordict.keys():  # chosen clips, from their first frame
            clip_ids = tensordict["clip_id"].reshape(-1).cpu().numpy()[rows].tolist()
        qpos, qvel = self.tracking.reset(rows, params, clip_ids=clip_ids)
        self.physics.place_seats(rows, self.tracking.seats(rows))
        self.physics.reset(rows, qpos, qvel)
        targets = self.control.start(rows, self._state())
        self.physics.set_targets(rows, targets.cpu().numpy())
        rows_t = torch.as_tensor(rows, device=self.device)
        fresh, _, _ = self._outputs(None if len(rows) == self.batch_size[0] else rows_t)
        if self._last is None or len(rows) == self.batch_size[0]:
            self._last = fresh
        else:
            self._last = self._last.clone()
            self._last[rows_t] = fresh
        self._flags[rows_t] = False
        out = self._last.clone(False)
        done = torch.zeros((*self.batch_size, 1), dtype=torch.bool, device=self.device)
        out.update({"done": done, "terminated": done.clone(), "truncated": done.clone()})
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        raw = self._checked_action(tensordict["action"])
        action = raw.clamp(self._low, self._high)  # out of range: clipped, and flagged in "action_clipped"
        n = self.batch_size[0]
        mask = tensordict.get("_step", None)  # torchrl's partial steps: only these envs step
        stepping = torch.ones(n, dtype=torch.bool, device=self.device) if mask is None else \
            mask.reshape(-1).to(self.device, torch.bool)
        rows = None if mask is None else torch.nonzero(stepping).reshape(-1)
        rows_np = None if rows is None else rows.cpu().numpy()
        targets = self.tracking.targets(action)
        applied, pushed, kicks = self.control.act(targets, action, self._times(), rows=rows_np)
        self.physics.kick(pushed, kicks)
        scale = float(self._assist)
        if scale > 0 or self._assisted:
            if self.backend != "mujoco":
                raise ValueError(f"assist_scale > 0 needs the 'mujoco' backend, this env runs on {self.backend!r}")
            self.physics.apply_pelvis_wrench(self.tracking.assist_wrench(self._state(), scale))
            self._assisted = scale > 0  # once more after it ends: that clears the last wrench
        self.tracking.advance(rows)
        diverged = self.physics.step(applied, rows_np)
        diverged &= stepping.cpu().numpy()
        diverged |= self.physics.too_fast(self.config.max_speed) & stepping.cpu().numpy()
        self.control.record(self._state(), rows_np)
        out, reward, failed, clip_over = self._step_outputs(rows)
        diverged_t = torch.as_tensor(diverged, device=self.device)
        if diverged.any():  # the last valid observation, reward 0, a failure
            bad = torch.nonzero(diverged_t).reshape(-1)
            out[bad] = self._last[bad]
            out["diverged"] = diverged_t[:, None]
            reward = torch.where(diverged_t, 0.0, reward)
        failed = failed & ~diverged_t
        terminated = failed | diverged_t
        truncated = clip_over & ~terminated
        ended = torch.nonzero(failed | truncated).reshape(-1)
        self.tracking.record_episode_ends(ended, failed[ended])
        flags = torch.stack([terminated, truncated], dim=1)[..., None]
        if rows is not None:  # the envs that did not step keep their last flags
            flags = torch.where(stepping[:, None, None], flags, self._flags)
            out["action_clipped"] = torch.where(stepping[:, None], (action != raw).any(dim=-1, keepdim=True),
                                                self._last["action_clipped"])
        else:
            out["action_clipped"] = (action != raw).any(dim=-1, keepdim=True)
        self._last, self._flags = out, flags.clone()  # the outputs hold views of flags: a reset must not change them
        result = out.clone(False)
        result.update({"reward": reward.float()[:, None], "terminated": flags[:, 0], "truncated": flags[:, 1],
                       "done": flags[:, 0] | flags[:, 1]})
        return result

    def _step_outputs(self, rows: torch.Tensor | None):
        """``(outputs [N], reward [N], failed [N], clip_over [N])`` after a step of ``rows`` (default: all);
        the other envs keep their last outputs, reward 0 and no new ending."""
        out, reward, step = self._outputs(rows)
        if rows is None:
            return out, reward, step.failed, step.clip_over
        n = self.batch_size[0]
        full = self._last.clone()
        full[rows] = out

        def spread(values, fill):
            whole = torch.full((n,), fill, dtype=values.dtype, device=self.device)
            whole[rows] = values
            return whole

        return full, spread(reward, 0.0), spread(step.failed, False), spread(step.clip_over, False)

    def _checked_action(self, action: torch.Tensor) -> torch.Tensor:
        expected = (*self.batch_size, NUM_JOINTS)
        if action.shape != expected:
            raise ValueError(f"key 'action' must have shape {expected}, got {tuple(action.shape)}")
        action = action.detach().to(self.device, torch.float64)
        finite = torch.isfinite(action).all(dim=-1)
        if not finite.all():
            bad = torch.nonzero(~finite).reshape(-1).tolist()
            raise ValueError(f"key 'action' holds non-finite values for envs {bad}")
        return action

    def _set_seed(self, seed: int | None) -> None:
        """Re-seed env ``i``'s random stream with ``seed + i`` (episodes drawn from then on follow it)."""
        seed = 0 if seed is None else int(seed)
        for i, random in enumerate(self.randoms):
            random.seed(seed + i)

    def close(self, *, raise_if_closed: bool = True) -> None:
        self.physics.close()
        super().close(raise_if_closed=raise_if_closed)
