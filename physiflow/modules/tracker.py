"""``MotionTracker``: the teacher-student G1 motion tracker (the paper's "Cerebellar brain").

* Teacher (privileged): a Gaussian actor and a critic on ``("observation", "teacher")`` — future
  reference frames, body-position errors, root velocity, randomised physical parameters.
* Student (deployable): a Gaussian actor on ``("observation", "student")`` — proprioception history and
  the current reference frame; its PPO critic sees the teacher observation (asymmetric actor-critic).

Actions are residual joint targets: the environment applies ``reference + action_scale * action``.
Observation normalisation (:class:`RunningNorm`) lives inside the modules and is saved with the weights.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from tensordict.nn import InteractionType, TensorDictModule
from torch import nn
from torchrl.modules import IndependentNormal, ProbabilisticActor, ValueOperator

from physiflow.modules.checkpoint import config_from_dict, load_weights, read_checkpoint_config, save_checkpoint
from physiflow.modules.normalization import RunningNorm

TEACHER_KEY = ("observation", "teacher")
STUDENT_KEY = ("observation", "student")


@dataclass
class TrackerConfig:
    """Sizes of the tracker networks (observation sizes come from the environment) and the task contract the
    tracker was trained under: what its observation holds and how its actions are applied. Checkpoints written
    before the contract was stored load with the values they were trained under (no anchor error, 0.25
    residual scale, 50 Hz, 5 history frames)."""

    student_dim: int
    teacher_dim: int
    action_dim: int = 29
    hidden: tuple[int, ...] = (256, 256, 128)
    init_log_std: float = -1.0  # initial exploration std exp(-1) = 0.37 (x action_scale 0.25 = 0.09 rad)
    anchor_observation: str = "none"  # TrackingConfig.anchor_observation of the observations
    action_scale: float = 0.25  # residual action scale ("uniform" scaling): target = reference + action_scale * a
    control_dt: float = 0.02
    history: int = 5
    future_steps: tuple[int, ...] = (1, 2, 5, 10, 25)
    pd_gains: str = "stiff"  # the PD servo scheme trained with (physiflow.robot.SERVO_SCHEMES)
    action_scaling: str = "uniform"  # TrackingConfig.action_scaling (see physiflow.envs.config.joint_action_scale)

    def tracking_contract(self) -> dict:
        """The :class:`~physiflow.envs.TrackingConfig` fields this tracker's observations and actions follow."""
        return {name: getattr(self, name) for name in CONTRACT_FIELDS}

    def joint_action_scale(self) -> torch.Tensor:
        """The residual per unit of action ``[29]`` (rad) that this tracker's actions are applied with."""
        from physiflow.envs.config import joint_action_scale

        return torch.as_tensor(joint_action_scale(action_scaling=self.action_scaling, action_scale=self.action_scale,
                                                  pd_gains=self.pd_gains), dtype=torch.float32)

    def action_bound(self) -> torch.Tensor:
        """The largest magnitude ``[29]`` of an action this tracker was trained with: the tracking env clips its
        actions into ``±bound`` (:func:`~physiflow.envs.config.action_bounds` of a residual task under this
        contract) before they move the targets and the last-action observation, so a deployment clips the same."""
        from physiflow.envs.config import action_bounds
        from physiflow.envs.tracking import TrackingConfig

        _, high = action_bounds(TrackingConfig(**self.tracking_contract()), None, None)
        return torch.as_tensor(high, dtype=torch.float32)

    @classmethod
    def for_task(cls, task_config, **sizes) -> TrackerConfig:
        """A config with the contract of a :class:`~physiflow.envs.TrackingConfig` and the observation sizes
        it gives."""
        from physiflow.envs.tracking import observation_sizes

        dims = observation_sizes(task_config)
        contract = {k: getattr(task_config, k) for k in CONTRACT_FIELDS}
        return cls(student_dim=dims["student"], teacher_dim=dims["teacher"], **contract, **sizes)


CONTRACT_FIELDS = ("anchor_observation", "action_scale", "control_dt", "history", "future_steps", "pd_gains",
                   "action_scaling")
"""The task fields a tracker is bound to: what its observation holds, how its actions are applied, and the
servos they drive (a tracker deployed in an env that differs in any of them is refused)."""


def mlp(in_dim: int, hidden: tuple[int, ...], out_dim: int) -> nn.Sequential:
    """ELU multilayer perceptron ``in_dim -> hidden... -> out_dim``."""
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(in_dim, width), nn.ELU()]
        in_dim = width
    layers.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*layers)


class GaussianPolicyHead(nn.Module):
    """``obs [..., D] -> (loc [..., A], scale [..., A])``: normalised MLP mean, state-independent std."""

    def __init__(self, norm: RunningNorm, in_dim: int, hidden: tuple[int, ...], action_dim: int, init_log_std: float,
                 *, layout: str = ""):
        super().__init__()
        self.norm, self.layout = norm, layout  # layout: the observation contract, named when an input disagrees
        self.net = mlp(in_dim, hidden, action_dim)
        self.log_std = nn.Parameter(torch.full((action_dim,), init_log_std))
        nn.init.zeros_(self.net[-1].bias)
        self.net[-1].weight.data.mul_(0.01)  # start near the reference (zero residual)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        _check_width(obs, self.net[0].in_features, self.layout)
        loc = self.net(self.norm(obs))
        return loc, self.log_std.exp().expand_as(loc)


class ValueHead(nn.Module):
    """``obs [..., D] -> value [..., 1]`` with input normalisation."""

    def __init__(self, norm: RunningNorm, in_dim: int, hidden: tuple[int, ...]):
        super().__init__()
        self.norm = norm
        self.net = mlp(in_dim, hidden, 1)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        _check_width(obs, self.net[0].in_features, "")
        return self.net(self.norm(obs))


def _check_width(obs: torch.Tensor, width: int, layout: str) -> None:
    """A ``ValueError`` naming both layouts when an observation is not ``width`` wide."""
    if obs.shape[-1] != width:
        raise ValueError(f"the tracker takes {width}-d observations{layout} but got {obs.shape[-1]}-d ones: the env "
                         "follows another tracking contract. Build a matching env with tracker.make_env(...) "
                         "(make_env('tracking', **tracker.config.tracking_contract(), ...))")


def gaussian_actor(head: GaussianPolicyHead, obs_key) -> ProbabilisticActor:
    """A TorchRL ``ProbabilisticActor`` sampling ``"action"`` from ``head``'s Normal, with its log-prob."""
    module = TensorDictModule(head, in_keys=[obs_key], out_keys=["loc", "scale"])
    return ProbabilisticActor(module, in_keys=["loc", "scale"], out_keys=["action"],
                              distribution_class=IndependentNormal, return_log_prob=True)


def deterministic_actor(actor: ProbabilisticActor) -> ProbabilisticActor:
    """``actor``'s network (shared, not copied) as an actor whose default interaction is the distribution's
    mean (torchrl's ``InteractionType.DETERMINISTIC``); a caller's ``set_exploration_type`` still wins."""
    return ProbabilisticActor(actor.module[0], in_keys=["loc", "scale"], out_keys=["action"],
                              distribution_class=IndependentNormal,
                              default_interaction_type=InteractionType.DETERMINISTIC)


class MotionTracker(nn.Module):
    """Teacher and student actors plus critics; see the module docstring.

    Attributes:
        teacher_actor, student_actor: ``ProbabilisticActor`` (``"loc"``, ``"scale"``, ``"action"``).
        teacher_critic, student_critic: ``ValueOperator`` writing ``"state_value"``.
        teacher_norm, student_norm: the :class:`RunningNorm` of each observation.
    """

    def __init__(self, config: TrackerConfig, *, teacher_key=TEACHER_KEY, student_key=STUDENT_KEY):
        super().__init__()
        self.config = config
        c = config
        self.teacher_norm = RunningNorm(c.teacher_dim)
        self.student_norm = RunningNorm(c.student_dim)
        layout = f" (contract {c.tracking_contract()})"
        self.teacher_head = GaussianPolicyHead(self.teacher_norm, c.teacher_dim, c.hidden, c.action_dim, c.init_log_std,
                                               layout=layout)
        self.student_head = GaussianPolicyHead(self.student_norm, c.student_dim, c.hidden, c.action_dim, c.init_log_std,
                                               layout=layout)
        self.teacher_value = ValueHead(self.teacher_norm, c.teacher_dim, c.hidden)
        self.student_value = ValueHead(self.teacher_norm, c.teacher_dim, c.hidden)
        self.teacher_actor = gaussian_actor(self.teacher_head, teacher_key)
        self.student_actor = gaussian_actor(self.student_head, student_key)
        self.teacher_critic = ValueOperator(self.teacher_value, in_keys=[teacher_key])
        self.student_critic = ValueOperator(self.student_value, in_keys=[teacher_key])
        self.teacher_key, self.student_key = teacher_key, student_key

    @torch.no_grad()
    def update_normalizers(self, batch) -> None:
        """Fold a collected batch's observations into the running statistics (once per batch)."""
        self.teacher_norm.update(batch.get(self.teacher_key))
        if self.student_key in batch.keys(include_nested=True):
            self.student_norm.update(batch.get(self.student_key))

    def make_env(self, **kwargs):
        """The batched tracking env this tracker was trained for: ``make_env("tracking", **kwargs)`` under the
        tracker's contract (:meth:`TrackerConfig.tracking_contract`); a contract field in ``kwargs`` that
        disagrees with the tracker's raises a ``ValueError`` naming both."""
        from physiflow.envs import make_env

        contract = self.config.tracking_contract()
        clash = {k: (kwargs[k], v) for k, v in contract.items() if k in kwargs and kwargs[k] != v}
        if clash:
            raise ValueError(f"env settings {clash} (asked, trained) differ from the tracker's contract")
        return make_env("tracking", **{**kwargs, **contract})

    def check_task(self, task_config) -> None:
        """A ``ValueError`` naming both when ``task_config`` (a :class:`~physiflow.envs.TrackingConfig`, or
        any config with the fields it has) differs from the tracker's contract: gains, action scales, rates
        or the observation layout it was trained with."""
        mine = self.config.tracking_contract()
        theirs = {k: getattr(task_config, k) for k in mine if hasattr(task_config, k)}
        wrong = {k: (theirs[k], mine[k]) for k in theirs if _canonical(theirs[k]) != _canonical(mine[k])}
        if wrong:
            raise ValueError(f"the tracker was trained under another contract than the env's: {wrong} (env, tracker)")

    def deterministic_student(self) -> ProbabilisticActor:
        """The deployable policy: the student actor with the mean action (``"action"``) as its default
        interaction (:func:`deterministic_actor`; the weights are the student's own)."""
        return deterministic_actor(self.student_actor)

    # ----------------------------------------------------------------- checkpoints
    def save(self, path: str | Path, *, extra: dict[str, str] | None = None) -> Path:
        """Weights and normalisation statistics as safetensors; the config goes into the metadata."""
        return save_checkpoint(self, path, kind="MotionTracker", config=asdict(self.config), extra=extra)

    @classmethod
    def load(cls, path: str | Path, *, device: str | torch.device = "cpu") -> MotionTracker:
        """A tracker from :meth:`save`'s file (config from the metadata), in eval mode on ``device``."""
        raw, _ = read_checkpoint_config(path, kind="MotionTracker")
        return load_weights(cls(config_from_dict(TrackerConfig, raw, source=path)), path).to(device).eval()

    def with_inputs_inserted(self, *, student_at: int, teacher_at: int, count: int,
                             config: TrackerConfig) -> MotionTracker:
        """A copy whose student and teacher observations have ``count`` new inputs at ``student_at`` and
        ``teacher_at``: zero weights (and neutral normalisation) for them, so it acts as this one does until
        training gives them weight. ``config``: the new tracker's config (its dims grown by ``count``)."""
        c = self.config
        if (config.student_dim, config.teacher_dim) != (c.student_dim + count, c.teacher_dim + count):
            raise ValueError(f"config dims {(config.student_dim, config.teacher_dim)} must be the old ones "
                             f"{(c.student_dim, c.teacher_dim)} + {count}")
        grown = MotionTracker(config, teacher_key=self.teacher_key, student_key=self.student_key)
        state = grown.state_dict()
        for name, value in self.state_dict().items():
            target = state[name]
            if value.shape == target.shape:
                target.copy_(value)
                continue
            axis = value.dim() - 1  # first-layer weights grow along inputs; normaliser buffers along features
            at = student_at if value.shape[axis] == c.student_dim else teacher_at
            kept = [slice(None)] * value.dim()
            before, after = list(kept), list(kept)
            before[axis], after[axis] = slice(0, at), slice(at + count, None)
            source_after = list(kept)
            source_after[axis] = slice(at, None)
            target.copy_(_neutral(name, target))
            target[tuple(before)] = value[tuple(before)]
            target[tuple(after)] = value[tuple(source_after)]
        grown.load_state_dict(state)
        return grown


def _canonical(value):
    return tuple(value) if isinstance(value, list) else value


def _neutral(name: str, tensor: torch.Tensor) -> torch.Tensor:
    """What a new input's entries start at: mean 0 and variance 1 in a normaliser, zero weights elsewhere."""
    return torch.ones_like(tensor) if name.endswith(".var") else torch.zeros_like(tensor)


__all__ = ["MotionTracker", "TrackerConfig"]
