"""Stage 1: train the motion tracker — teacher with PPO, then student with PPO + BC (DAgger) — in TorchRL.

``TrackerTrainer`` runs a torchrl collector over the batched tracking environment (``AsyncCollector`` in a
second process by default, ``Collector`` in-process with ``collector="sync"``), PPO epochs with a
KL-adaptive learning rate, CSV logging (torchrl's ``CSVLogger``), a progress bar, periodic evaluation on
held-out clips, and safetensors checkpoints from which training resumes (weights, normalisers,
optimiser, schedules, sampling weights, counters and random states; episodes restart). Only the in-process
collector is reproducible run to run: with the asynchronous one, when the collector process picks up new
weights depends on timing.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from tensordict import TensorDictBase
from torchrl.collectors import AsyncCollector, Collector
from torchrl.envs import RewardSum, StepCounter, TransformedEnv
from torchrl.record.loggers.csv import CSVLogger
from torchrl.weight_update import SharedMemWeightSyncScheme
from tqdm import tqdm

from physiflow.envs import DomainRandomization, TrackingConfig, make_env
from physiflow.envs.tracking import BEYONDMIMIC_START_NOISE, PelvisAssist, StartNoise, TrackingRewards
from physiflow.losses.common import total_loss
from physiflow.losses.tracking import LinearSchedule, TrackingPPOBCLoss, asymmetric_ppo_loss, teacher_ppo_loss
from physiflow.modules.tracker import MotionTracker, TrackerConfig
from physiflow.motion.library import MotionLibrary
from physiflow.motion.tasks import TASKS, TOLERANCES
from physiflow.trainers import optimisation_step

PEER_REWARDS = TrackingRewards(action_rate=0.01, foot_slip=0.02)
"""The peers' reward balance for actions in [-1, 1]: the tracking kernels of :class:`TrackingRewards` with small
penalties beside them, so that staying alive pays even under wide exploration (BeyondMimic's ratio)."""

PHASES = ("ppo", "teacher", "student")
WORLD_VARIANTS = ("ground_truth_motion", "physiflow", "oracle_intent")
"""What the in-training world check runs (:attr:`TrackerTrainConfig.world_variant`)."""


def world_log_prefix(variant: str) -> str:
    """The start of the world check's logged names for ``variant`` (:data:`WORLD_VARIANTS`): none for the
    ground-truth motion (``world_success``), ``<variant>_`` for a check through a system (``physiflow_world_success``),
    so that each check has a curve of its own."""
    return "" if variant == "ground_truth_motion" else f"{variant}_"


@dataclass
class TrackerTrainConfig:
    """Stage-1 hyper-parameters. The defaults are the peers' recipe (BeyondMimic, mjlab) at the CPU scale: one
    asymmetric PPO stage on the student, armature-derived PD gains, per-joint action scales with actions in
    [-1, 1], small penalties, terminations at the evaluation's position tolerance. :meth:`paper` gives the
    paper's teacher -> student recipe as it was trained before (stiff gains, one action scale); see the README
    for a GPU-scale configuration."""

    # "ppo": the student with an asymmetric critic, one stage; "teacher" (PPO) then "student" (PPO + BC toward
    # a trained teacher): the paper's two phases
    phase: str = "ppo"
    # "async": torchrl's AsyncCollector steps the envs in a second process while the PPO update runs here
    # (the batch being updated on was collected by the policy one update older; PPO's ratio uses the
    # recorded log-probs, so that is corrected for); "sync": torchrl's Collector in this process, on-policy
    # and reproducible run to run.
    collector: str = "async"
    # "mujoco": C MuJoCo, one model per env stepped on threads; "warp": one MuJoCo Warp model on `device`
    # (the warp extra; GPU scale: num_envs=4096, steps_per_env=24, collector="sync")
    backend: str = "mujoco"
    device: str = "cpu"  # where the env's outputs, the tracker and the PPO update live
    num_envs: int = 64  # a wider batch amortises the per-step task and TorchRL cost (python -m physiflow.bench env)
    steps_per_env: int = 16  # rollout length per iteration; frames per batch = num_envs * steps_per_env
    total_frames: int = 1_000_000
    epochs: int = 5
    minibatches: int = 4
    lr: float = 3e-4
    kl_target: float = 0.02
    clip_epsilon: float = 0.2
    gamma: float = 0.99
    lmbda: float = 0.95
    max_grad_norm: float = 1.0
    reward_scale: float = 0.1
    entropy_coeff: float = 0.0
    bc_start: float = 1.0  # student: BC coefficient annealed linearly ...
    bc_end: float = 0.1  # ... to this over bc_updates iterations
    bc_updates: int = 200
    bc_type: str = "mse"
    timestep: float = 0.005  # 200 Hz physics/PD for training (as BeyondMimic/mjlab); evaluation runs at 1 kHz
    randomization: DomainRandomization = field(default_factory=DomainRandomization)
    anchor_observation: str = "pose"  # the anchor error in the student's input (see TrackingConfig)
    hold_seconds: float = 2.0  # episodes run on past a clip's end, holding its last frame (as the scenes do)
    start_noise: StartNoise = field(default_factory=lambda: BEYONDMIMIC_START_NOISE)
    pd_gains: str = "armature"  # the PD servo scheme (physiflow.robot.SERVO_SCHEMES); the deployed PD is this one
    action_scaling: str = "torque"  # per-joint residual scales, actions in [-1, 1] (TrackingConfig.action_scaling)
    rewards: TrackingRewards = field(default_factory=lambda: PEER_REWARDS)
    max_anchor_drift: float = TOLERANCES["position_m"]  # terminate where the evaluation's tasks would fail
    contacts: str = "pairs"  # training physics: explicit contact pairs (physiflow.envs.contacts); evaluation: full
    solver: str = "fast"  # training physics: few solver iterations; evaluation: the model's
    init_log_std: float = -2.3  # initial exploration std exp(-2.3) = 0.1 of each joint's action range
    # an assistive wrench on the pelvis toward the reference on clips with a seat (PelvisAssist, a training aid):
    # (first, last) frames; its scale is 1 until `first` and falls linearly to 0 at `last`. None: no assist
    assist_frames: tuple[int, int] | None = None
    assist: PelvisAssist = field(default_factory=PelvisAssist)
    world_every_minutes: float = 10.0  # a nine-task ground-truth-motion evaluation in physics this often (0: off)
    # what that evaluation runs: the ground-truth motion, or a planning variant ("physiflow") of the system handed
    # to the trainer (TrackerTrainer(world_system=...)) with the tracker being trained as its controller
    world_variant: str = "ground_truth_motion"
    world_tasks: tuple[str, ...] = TASKS  # the tasks it runs
    world_episodes: int = 1  # episodes per task of that evaluation (fixed seeds)
    world_seed: int = 1000
    seed: int = 0
    eval_every: int = 100  # iterations
    checkpoint_every: int = 25
    eval_clips: int = 4  # held-out clips evaluated (first ones of the validation split)

    def __post_init__(self):
        if self.phase not in PHASES:
            raise ValueError(f"phase must be one of {list(PHASES)}, got {self.phase!r}")
        if self.backend == "warp" and self.contacts != "full":
            raise ValueError(f"contacts={self.contacts!r} with backend='warp': the warp backend randomises geom "
                             "friction only, not the explicit pairs'; use contacts='full'")
        if self.world_episodes < 1:
            raise ValueError(f"world_episodes must be >= 1, got {self.world_episodes}")
        unknown = [t for t in self.world_tasks if t not in TASKS]
        if unknown or not self.world_tasks:
            raise ValueError(f"world_tasks must be some of {list(TASKS)}, got {list(self.world_tasks)}")
        if self.world_variant not in WORLD_VARIANTS:
            raise ValueError(f"world_variant must be one of {list(WORLD_VARIANTS)}, got {self.world_variant!r}")
        self.task_config()  # an unknown gain scheme or action scaling is named here, before any env is built
        if self.assist_frames is not None:
            first, last = self.assist_frames
            if not 0 <= first < last:
                raise ValueError(f"assist_frames must be (first, last) frames with 0 <= first < last, got "
                                 f"{self.assist_frames!r}")
            if self.backend != "mujoco":
                raise ValueError(f"assist_frames needs backend='mujoco', got {self.backend!r}")

    def assist_scale_at(self, frames: int) -> float:
        """The pelvis assist's scale after ``frames`` training frames (:attr:`assist_frames`)."""
        if self.assist_frames is None:
            return 0.0
        first, last = self.assist_frames
        return min(1.0, max(0.0, (last - frames) / (last - first)))

    @classmethod
    def paper(cls, **overrides) -> TrackerTrainConfig:
        """The recipe the shipped student was trained with: teacher -> student phases, stiff gains, one action
        scale (0.25 rad, actions in +-4), :class:`TrackingRewards`' penalties, no drift termination, the full
        contact model and solver."""
        recipe = {"phase": "teacher", "pd_gains": "stiff", "action_scaling": "uniform", "rewards": TrackingRewards(),
                  "max_anchor_drift": math.inf, "init_log_std": -1.0, "contacts": "full", "solver": "exact"}
        return cls(**{**recipe, **overrides})

    @property
    def frames_per_batch(self) -> int:
        return self.num_envs * self.steps_per_env

    def task_kwargs(self) -> dict:
        """The :class:`TrackingConfig` fields of the task trained on (``make_env("tracking", **task_kwargs())``)."""
        return {"timestep": self.timestep, "randomization": self.randomization, "hold_seconds": self.hold_seconds,
                "anchor_observation": self.anchor_observation, "start_noise": self.start_noise,
                "pd_gains": self.pd_gains, "action_scaling": self.action_scaling, "rewards": self.rewards,
                "max_anchor_drift": self.max_anchor_drift, "contacts": self.contacts, "solver": self.solver,
                "assist": self.assist}

    def task_config(self) -> TrackingConfig:
        """The tracking task trained on."""
        return TrackingConfig(**self.task_kwargs())


class TrackerTrainer:
    """Train a :class:`MotionTracker` on a :class:`MotionLibrary`; see the module docstring.

    Args:
        library: training motions (adaptive sampling weights are updated by the environments).
        config: hyper-parameters.
        out_dir: where ``logs/`` (CSV) and ``checkpoints/`` go.
        tracker: a tracker to continue from (the student phase needs its trained teacher).
        eval_library: held-out motions for periodic evaluation (optional).
        world_system: the :class:`~physiflow.modules.system.PhysiFlowSystem` whose ``config.world_variant`` the
            world check runs, with the tracker being trained in place of its own (needed unless that variant is
            the ground-truth motion).
    """

    def __init__(self, library: MotionLibrary, config: TrackerTrainConfig, out_dir: str | Path, *,
                 tracker: MotionTracker | None = None, eval_library: MotionLibrary | None = None,
                 world_system=None):
        if (config.world_variant == "ground_truth_motion") != (world_system is None):
            raise ValueError(f"world_system: the world check runs {config.world_variant!r}, which needs a system "
                             "exactly when it is not the ground-truth motion")
        if world_system is not None and not world_system.available(config.world_variant, "physics"):
            raise ValueError(f"world_system cannot run {config.world_variant!r} in physics")
        self.world_system = world_system
        if config.collector not in ("async", "sync"):
            raise ValueError(f"collector must be 'async' or 'sync', got {config.collector!r}")
        if config.backend == "warp" and config.collector != "sync":
            raise ValueError("the warp backend steps its worlds in this process: use collector='sync'")
        self.config, self.library, self.eval_library = config, library, eval_library
        self.out_dir = Path(out_dir)
        torch.manual_seed(config.seed)
        # the pelvis assist's scale, in shared memory: the collector's envs read it in their process
        self.assist_scale = torch.zeros((), dtype=torch.float64).share_memory_()
        self.env = training_env(library, config, config.seed, assist_scale=self.assist_scale)
        fresh = TrackerConfig.for_task(config.task_config(), init_log_std=config.init_log_std)
        self.tracker = (tracker or MotionTracker(fresh)).to(config.device)
        self.tracker.check_task(config.task_config())
        self.loss = self._make_loss()
        self.optimizer = torch.optim.Adam(self.loss.parameters(), lr=config.lr, fused=True)
        self.iteration, self.frames = 0, 0
        self.best_world_success = -1.0  # the best world_success so far (its policy: best_checkpoint)
        self.iteration_ends: list[float] = []  # perf_counter() at the end of each iteration of the last train()
        self._weight_sync: SharedMemWeightSyncScheme | None = None
        self.logger = CSVLogger(exp_name=config.phase, log_dir=str(self.out_dir / "logs"))

    # ----------------------------------------------------------------- construction
    def _make_collector(self, total_frames: int):
        c = self.config
        if c.collector == "sync":
            return Collector(self.env, self.actor, frames_per_batch=c.frames_per_batch, total_frames=total_frames,
                             auto_register_policy_transforms=False)
        # The library travels as a process argument: torch shares its tensors, so the sampling weights that
        # the envs there update are the ones this process checkpoints.
        seed = c.seed + self.iteration
        self._weight_sync = SharedMemWeightSyncScheme(atomic=True)
        return AsyncCollector(training_env, self.actor, frames_per_batch=c.frames_per_batch, total_frames=total_frames,
                              create_env_kwargs={"library": self.library, "config": c, "seed": seed,
                                                 "assist_scale": self.assist_scale},
                              weight_sync_schemes={"policy": self._weight_sync})

    def _shutdown(self, collector) -> None:
        collector.shutdown()
        if self._weight_sync is not None:  # now, not at interpreter exit, where its __del__ can hang (torchrl 0.15)
            self._weight_sync.shutdown()
            self._weight_sync = None

    @property
    def actor(self):
        return self.tracker.teacher_actor if self.config.phase == "teacher" else self.tracker.student_actor

    def _make_loss(self):
        c = self.config
        if c.phase in ("teacher", "ppo"):
            make = teacher_ppo_loss if c.phase == "teacher" else asymmetric_ppo_loss
            return make(self.tracker, gamma=c.gamma, lmbda=c.lmbda, clip_epsilon=c.clip_epsilon,
                        entropy_coeff=c.entropy_coeff)
        self.tracker.student_value.load_state_dict(self.tracker.teacher_value.state_dict())
        loss = TrackingPPOBCLoss(
            self.tracker.student_actor, self.tracker.student_critic, self.tracker.teacher_actor, bc_type=c.bc_type,
            bc_coef=LinearSchedule(c.bc_start, c.bc_end, c.bc_updates), clip_epsilon=c.clip_epsilon,
            entropy_bonus=c.entropy_coeff > 0, entropy_coeff=c.entropy_coeff or None, critic_coeff=1.0,
            loss_critic_type="l2", normalize_advantage=True,
        )  # fmt: skip
        loss.make_value_estimator(gamma=c.gamma, lmbda=c.lmbda)
        for p in self.tracker.teacher_head.parameters():
            p.requires_grad_(False)
        return loss

    # ----------------------------------------------------------------- one iteration
    @torch.no_grad()
    def _prepare(self, batch: TensorDictBase) -> TensorDictBase:
        batch["next", "reward"] = batch["next", "reward"] * self.config.reward_scale
        if self.config.collector == "async":
            self._use_proximal_log_probs(batch)
        self.loss.value_estimator(batch)
        if self.config.phase == "student":
            labels = self.tracker.teacher_actor.get_dist_params(batch.select(*self.tracker.teacher_actor.in_keys))
            batch["teacher_loc"], batch["teacher_scale"] = labels["loc"], labels["scale"]
        return batch.select(*self._update_keys(), strict=False).reshape(-1)

    def _use_proximal_log_probs(self, batch: TensorDictBase) -> None:
        """Replace the recorded log-probs by the current policy's (decoupled PPO's proximal policy).

        The asynchronous collector's batch comes from the policy one update older; with its log-probs, PPO's
        ratio, clipping and KL would include the previous update's step, and the KL-adaptive learning rate
        would shrink to its floor. Measured from the policy at the start of this update, they see only this
        update's step (the one-update lag itself is left uncorrected)."""
        keys = self.loss.tensor_keys
        distribution = self.actor.get_dist(batch)
        batch[keys.sample_log_prob] = distribution.log_prob(batch[keys.action]).reshape(
            batch[keys.sample_log_prob].shape)

    def _update_keys(self) -> list:
        """The entries the PPO epochs read: indexing minibatches out of only these is ~2x cheaper."""
        keys = self.loss.tensor_keys
        wanted = [*self.actor.in_keys, *self.loss.critic_network.in_keys, keys.action, keys.sample_log_prob,
                  keys.advantage, keys.value_target, keys.value]
        if isinstance(self.loss, TrackingPPOBCLoss):
            wanted += [keys.teacher_loc, keys.teacher_scale]
        return list(dict.fromkeys(wanted))

    def _update(self, flat: TensorDictBase) -> dict[str, float]:
        c = self.config
        size = flat.shape[0] // c.minibatches
        stats: dict[str, list[float]] = {}
        for _ in range(c.epochs):
            kls = []
            for idx in torch.randperm(flat.shape[0]).split(size):
                out = self.loss(flat[idx])
                optimisation_step(total_loss(out), self.optimizer, clip_parameters=self.loss.parameters(),
                                  max_grad_norm=c.max_grad_norm)
                kls.append(float(out["kl_approx"]) if "kl_approx" in out.keys() else 0.0)
                for k, v in out.items():
                    if v.numel() == 1:
                        stats.setdefault(k, []).append(float(v.detach()))
            if np.mean(kls) > 2 * c.kl_target:  # early stop: the policy moved far enough
                break
        kl = float(np.mean(stats.get("kl_approx", [0.0])))
        self._adapt_lr(kl)
        return {k: float(np.mean(v)) for k, v in stats.items()}

    def _adapt_lr(self, kl: float) -> None:
        c = self.config
        for group in self.optimizer.param_groups:
            if kl > 2 * c.kl_target:
                group["lr"] = max(group["lr"] / 1.5, 1e-5)
            elif kl < c.kl_target / 2:
                group["lr"] = min(group["lr"] * 1.5, 1e-2)

    # ----------------------------------------------------------------- loop
    def train(self, *, max_minutes: float | None = None) -> dict[str, float]:
        """Train until ``total_frames`` (or ``max_minutes`` of wall time); returns the last log row."""
        c = self.config
        remaining = max(c.total_frames - self.frames, c.frames_per_batch)
        self.assist_scale.fill_(c.assist_scale_at(self.frames))
        collector = self._make_collector(remaining)
        start, self.iteration_ends = time.perf_counter(), []
        self._last_world = start
        progress = tqdm(total=remaining, desc=f"tracker {c.phase}", unit="frame")
        row = {}
        try:
            row = self._train_loop(collector, progress, start, max_minutes)
        finally:  # an interrupted run (Ctrl-C, SIGTERM as KeyboardInterrupt) keeps its last state too
            self._shutdown(collector)
            progress.close()
            self.save_checkpoint()
        return row

    def _train_loop(self, collector, progress, start: float, max_minutes: float | None) -> dict[str, float]:
        c, row, last = self.config, {}, start
        for batch in collector:
            episode = self._episode_stats(batch)
            flat = self._prepare(batch)
            row = self._update(flat)
            self.tracker.update_normalizers(batch)  # after the update: the batch's log-probs stay consistent
            if isinstance(self.loss, TrackingPPOBCLoss):
                self.loss.step_schedule()
            collector.update_policy_weights_()
            self.iteration += 1
            self.frames += batch.numel()
            if c.assist_frames is not None:
                row["assist_scale"] = float(self.assist_scale)  # the scale this batch was collected under
                self.assist_scale.fill_(c.assist_scale_at(self.frames))
            now = time.perf_counter()
            self.iteration_ends.append(now)
            row.update(episode, frames=self.frames, lr=self.optimizer.param_groups[0]["lr"],
                       fps=batch.numel() / (now - last), wall_minutes=(now - start) / 60)
            last = now
            if self.eval_library is not None and self.iteration % c.eval_every == 0:
                row.update({f"eval_{k}": v for k, v in self.evaluate().items() if isinstance(v, float)})
            if c.world_every_minutes > 0 and now - self._last_world > 60 * c.world_every_minutes:
                row.update(self._world_checkpoint())
                self._last_world = time.perf_counter()
            for key, value in row.items():
                self.logger.log_scalar(key, value, step=self.frames)
            if self.iteration % c.checkpoint_every == 0:
                self.save_checkpoint()
            progress.update(batch.numel())
            progress.set_postfix(reward=f"{episode.get('episode_reward', float('nan')):.2f}",
                                 body_mm=f"{1e3 * episode.get('body_pos_error_m', float('nan')):.0f}")
            if max_minutes is not None and time.perf_counter() - start > 60 * max_minutes:
                break
        return row

    @staticmethod
    def _episode_stats(batch: TensorDictBase) -> dict[str, float]:
        done = batch["next", "done"].squeeze(-1)
        stats = {"body_pos_error_m": float(batch["next", "metrics", "body_pos_error_m"].mean()),
                 "joint_error_rad": float(batch["next", "metrics", "joint_error_rad"].mean()),
                 "step_reward": float(batch["next", "reward"].mean())}
        terms = batch["next", "reward_terms"]
        stats.update({f"reward_{name}": float(terms[name].mean()) for name in terms.keys()})
        if done.any():
            stats["episode_reward"] = float(batch["next", "episode_reward"][done].mean())
            stats["episode_length"] = float(batch["next", "step_count"][done].float().mean())
            stats["failure_rate"] = float(batch["next", "terminated"].squeeze(-1)[done].float().mean())
        return stats

    def _cpu_tracker(self) -> MotionTracker:
        return self.tracker if self.config.device == "cpu" else copy.deepcopy(self.tracker).cpu()

    def evaluate(self) -> dict[str, float]:
        """Closed-loop evaluation of the current policy on the first held-out clips (1 kHz, no DR)."""
        from physiflow.eval.tracking import evaluate_tracker

        clips = self.eval_library.clips[: self.config.eval_clips]
        policy = "teacher" if self.config.phase == "teacher" else "student"
        return evaluate_tracker(self._cpu_tracker(), clips, policy=policy)["summary"]

    def world_success(self) -> dict[str, float]:
        """The deployable student on the nine tasks (``world_tasks``) in the scenes, in physics at 1 kHz
        (``world_episodes`` per task, seeds from ``world_seed``), under the ground-truth motion or the
        ``world_system``'s planner (``world_variant``): ``world_success`` (mean over tasks), ``world_falls``
        (share of episodes that fell) and ``world_success_<task>``. Training's random state is left as it was."""
        from physiflow.eval.tasks import run_episodes
        from physiflow.modules.system import GroundTruthSystem

        c, tracker = self.config, self._cpu_tracker()
        system = GroundTruthSystem(tracker) if self.world_system is None else self.world_system.with_tracker(tracker)
        with torch.random.fork_rng(), torch.no_grad():
            records = {task: run_episodes(system, c.world_variant, "physics", task, episodes=c.world_episodes,
                                          seed=c.world_seed) for task in c.world_tasks}
        per_task = {task: float(np.mean([r["success"] for r in rs])) for task, rs in records.items()}
        falls = [r["fell"] for rs in records.values() for r in rs]
        return {"world_success": float(np.mean(list(per_task.values()))), "world_falls": float(np.mean(falls)),
                **{f"world_success_{task}": v for task, v in per_task.items()}}

    def _world_checkpoint(self) -> dict[str, float]:
        """:meth:`world_success`, keeping the best policy by it (:attr:`best_checkpoint`)."""
        if self.config.phase == "teacher":
            return {}
        result = self.world_success()
        if result["world_success"] > self.best_world_success:
            self.best_world_success = result["world_success"]
            self.tracker.save(self.best_checkpoint, extra={"phase": self.config.phase, "frames": str(self.frames),
                                                           "world_success": str(self.best_world_success),
                                                           "world_variant": self.config.world_variant})
        prefix = world_log_prefix(self.config.world_variant)
        return {f"{prefix}{k}": v for k, v in result.items()}

    @property
    def best_checkpoint(self) -> Path:
        """The best policy by the world check: ``checkpoints/best_<phase>.safetensors`` under the ground-truth
        motion, ``best_<phase>_<world_variant>.safetensors`` under a system's planner."""
        c = self.config
        suffix = "" if c.world_variant == "ground_truth_motion" else f"_{c.world_variant}"
        return self.out_dir / "checkpoints" / f"best_{c.phase}{suffix}.safetensors"

    # ----------------------------------------------------------------- checkpoints
    def save_checkpoint(self) -> Path:
        """``checkpoints/{phase}.safetensors`` (weights) + ``{phase}_state.safetensors`` (training state)."""
        folder = self.out_dir / "checkpoints"
        path = self.tracker.save(folder / f"{self.config.phase}.safetensors",
                                 extra={"phase": self.config.phase, "frames": str(self.frames)})
        tensors, meta = _flatten_optimizer(self.optimizer.state_dict())
        tensors["library_bin_failure"] = self.library.bin_failure.cpu()
        tensors["torch_rng"] = torch.get_rng_state()
        tensors["loss_schedule_step"] = self.loss.schedule_step.clone() if hasattr(self.loss, "schedule_step") \
            else torch.zeros((), dtype=torch.long)
        meta.update(iteration=str(self.iteration), frames=str(self.frames),
                    best_world_success=str(self.best_world_success), world_variant=self.config.world_variant,
                    config=json.dumps(dataclasses.asdict(self.config), default=str))
        save_file(tensors, str(folder / f"{self.config.phase}_state.safetensors"), metadata=meta)
        return path

    def load_checkpoint(self, folder: str | Path) -> None:
        """Resume from :meth:`save_checkpoint`'s files in ``folder``."""
        from safetensors import safe_open

        folder = Path(folder)
        tracker = MotionTracker.load(folder / f"{self.config.phase}.safetensors")
        self.tracker.load_state_dict(tracker.state_dict())
        state_path = folder / f"{self.config.phase}_state.safetensors"
        tensors = load_file(str(state_path))
        with safe_open(str(state_path), framework="pt") as f:
            meta = f.metadata()
        self.optimizer.load_state_dict(_unflatten_optimizer(tensors, meta))
        for group in self.optimizer.param_groups:  # checkpoints from before the fused optimiser
            group["fused"], group["foreach"] = True, None
        self._restore_sampling_weights(tensors["library_bin_failure"], state_path)
        torch.set_rng_state(tensors["torch_rng"])
        if hasattr(self.loss, "schedule_step"):
            self.loss.schedule_step.copy_(tensors["loss_schedule_step"])
        self.iteration, self.frames = int(meta["iteration"]), int(meta["frames"])
        same_check = meta.get("world_variant", "ground_truth_motion") == self.config.world_variant
        saved_best = float(meta.get("best_world_success", -1.0)) if same_check else -1.0
        self.best_world_success = max(saved_best, _recorded_world_success(self.best_checkpoint))  # a best policy
        # saved after the last state; a check of another variant starts its own best
        self.env.set_seed(self.config.seed + self.iteration)  # fresh episodes, a seed that depends on progress

    def _restore_sampling_weights(self, saved: torch.Tensor, path: Path) -> None:
        if saved.shape == self.library.bin_failure.shape:
            self.library.bin_failure.copy_(saved)
            return
        warnings.warn(f"{path}: its adaptive sampling weights are for a motion library of {saved.numel()} bins, "
                      f"this one has {self.library.bin_failure.numel()}: they restart uniform", stacklevel=3)


def _recorded_world_success(path: Path) -> float:
    """The ``world_success`` a best-policy checkpoint records (-1 where there is none)."""
    if not path.is_file():
        return -1.0
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        return float((f.metadata() or {}).get("world_success", -1.0))


def _flatten_optimizer(state: dict) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    tensors, scalars = {}, {}
    for pid, entry in state["state"].items():
        for name, value in entry.items():
            if torch.is_tensor(value):
                tensors[f"optim.{pid}.{name}"] = value.contiguous()
            else:
                scalars[f"{pid}.{name}"] = value
    return tensors, {"param_groups": json.dumps(state["param_groups"]), "optim_scalars": json.dumps(scalars)}


def _unflatten_optimizer(tensors: dict[str, torch.Tensor], meta: dict[str, str]) -> dict:
    state: dict[int, dict] = {}
    for key, value in tensors.items():
        if key.startswith("optim."):
            _, pid, name = key.split(".", 2)
            state.setdefault(int(pid), {})[name] = value
    for key, value in json.loads(meta["optim_scalars"]).items():
        pid, name = key.split(".", 1)
        state.setdefault(int(pid), {})[name] = value
    return {"state": dict(sorted(state.items())), "param_groups": json.loads(meta["param_groups"])}


def training_env(library: MotionLibrary, config: TrackerTrainConfig, seed: int,
                 assist_scale: torch.Tensor | None = None) -> TransformedEnv:
    """The batched tracking env of stage 1 (``config.num_envs`` envs, training physics, domain randomisation),
    with the episode return (``"episode_reward"``) and ``"step_count"``; ``assist_scale``: the 0-d tensor its
    pelvis assist reads (:class:`~physiflow.envs.TrackingEnv`). A module-level function, so that a collector
    process can build it."""
    env = make_env("tracking", num_envs=config.num_envs, seed=seed, motions=library, backend=config.backend,
                   device=config.device, assist_scale=assist_scale, **config.task_kwargs())
    return TransformedEnv(env, RewardSum(in_keys=["reward"], out_keys=["episode_reward"])).append_transform(
        StepCounter())


def frames_per_second(trainer: TrackerTrainer, iterations: int) -> float:
    """Steady-state training frames/s (collection + update): ``iterations`` timed iterations after one warm-up
    iteration, which also absorbs starting the collector (and its process)."""
    c = trainer.config
    trainer.config = dataclasses.replace(c, total_frames=trainer.frames + (iterations + 1) * c.frames_per_batch,
                                         checkpoint_every=math.inf, eval_every=math.inf)
    trainer.train()
    trainer.config = c
    ends = trainer.iteration_ends
    return (len(ends) - 1) * c.frames_per_batch / (ends[-1] - ends[0])
