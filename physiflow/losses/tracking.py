"""Tracker losses: one asymmetric PPO stage for the student (the peers' recipe); or the paper's two phases, PPO for
the teacher, then PPO + behaviour cloning (DAgger) toward the teacher for the student."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from physiflow.losses.common import gaussian_kl


@dataclass(frozen=True)
class LinearSchedule:
    """``start`` at step 0, linearly to ``end`` at ``steps``, constant after."""

    start: float = 1.0
    end: float = 0.1
    steps: int = 1000

    def __call__(self, step: int) -> float:
        fraction = min(max(step, 0) / max(self.steps, 1), 1.0)
        return self.start + (self.end - self.start) * fraction


def teacher_ppo_loss(tracker, **ppo) -> ClipPPOLoss:
    """torchrl's ``ClipPPOLoss`` on the tracker's privileged teacher (the paper's first phase), with a GAE value
    estimator. ``ppo``: ``gamma``, ``lmbda``, ``clip_epsilon``, ``critic_coeff``, ``entropy_coeff``.

    Non-functional (``functional=False``): the loss uses the modules' own parameters and buffers, so the
    running observation statistics that the trainer updates are the ones the loss sees.
    """
    return _clip_ppo(tracker.teacher_actor, tracker.teacher_critic, **ppo)


def asymmetric_ppo_loss(tracker, **ppo) -> ClipPPOLoss:
    """torchrl's ``ClipPPOLoss`` on the deployable student with the critic on the privileged observation
    (asymmetric actor-critic in one PPO stage, as BeyondMimic, mjlab and Playground train); as
    :func:`teacher_ppo_loss` otherwise."""
    return _clip_ppo(tracker.student_actor, tracker.student_critic, **ppo)


def _clip_ppo(actor, critic, *, gamma: float = 0.99, lmbda: float = 0.95, clip_epsilon: float = 0.2,
              critic_coeff: float = 1.0, entropy_coeff: float = 0.0) -> ClipPPOLoss:
    loss = ClipPPOLoss(actor, critic, clip_epsilon=clip_epsilon, entropy_bonus=entropy_coeff > 0,
                       entropy_coeff=entropy_coeff or None, critic_coeff=critic_coeff, loss_critic_type="l2",
                       normalize_advantage=True, functional=False)
    loss.make_value_estimator(GAE, gamma=gamma, lmbda=lmbda, value_network=critic)
    return loss


class TrackingPPOBCLoss(ClipPPOLoss):
    """Student loss: clipped PPO on the student's own rollouts + a BC/DAgger term toward the teacher.

    ``loss_bc = bc_coef(step) * d(student, teacher)`` where ``d`` is the mean squared error between the
    action means (``bc_type="mse"``) or ``KL(teacher || student)`` of the Gaussians (``bc_type="kl"``).
    The teacher's ``loc``/``scale`` are read from the batch (keys ``teacher_loc``/``teacher_scale``,
    labelled during collection) or, when absent, computed by ``teacher_network`` without gradients.
    ``ppo_coeff=0`` gives pure DAgger. Call :meth:`step_schedule` once per update to anneal ``bc_coef``.

    Returns ``loss_objective``, ``loss_critic``, ``loss_bc`` (and ``loss_entropy`` with an entropy bonus),
    plus detached ``bc_coef``, ``bc_distance``, ``kl_approx``, ``clip_fraction``.
    """

    @dataclass
    class _AcceptedKeys(ClipPPOLoss._AcceptedKeys):
        """Adds ``teacher_loc`` and ``teacher_scale`` (the teacher's action distribution per sample)."""

        teacher_loc: str = "teacher_loc"
        teacher_scale: str = "teacher_scale"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    def __init__(self, actor_network, critic_network, teacher_network=None, *, bc_type: str = "mse",
                 bc_coef: LinearSchedule | float = 1.0, ppo_coeff: float = 1.0, **ppo_kwargs):
        if bc_type not in ("mse", "kl"):
            raise ValueError(f"bc_type must be 'mse' or 'kl', got {bc_type!r}")
        ppo_kwargs.setdefault("functional", False)  # share the modules' normalisation buffers (see above)
        super().__init__(actor_network, critic_network, **ppo_kwargs)
        self.teacher_network = teacher_network
        self.bc_type = bc_type
        self.bc_schedule = bc_coef if isinstance(bc_coef, LinearSchedule) else LinearSchedule(bc_coef, bc_coef, 1)
        self.ppo_coeff = ppo_coeff
        self.register_buffer("schedule_step", torch.zeros((), dtype=torch.long))

    def step_schedule(self) -> None:
        """Advance the BC-coefficient schedule by one update."""
        self.schedule_step += 1

    def _teacher(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        keys = self.tensor_keys
        if keys.teacher_loc in tensordict.keys():
            return tensordict.get(keys.teacher_loc), tensordict.get(keys.teacher_scale)
        if self.teacher_network is None:
            raise KeyError(f"no '{keys.teacher_loc}' in the batch and no teacher_network to compute it")
        with torch.no_grad():
            out = self.teacher_network(tensordict.select(*self.teacher_network.in_keys).clone())
        return out.get("loc"), out.get("scale")

    def _student(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        if self.functional:
            with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
                dist = self.actor_network.get_dist(tensordict)
        else:
            dist = self.actor_network.get_dist(tensordict)
        base = dist.base_dist
        return base.loc, base.scale

    def bc_distance(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Mean distance between the student's and the teacher's action distributions on a batch."""
        t_loc, t_scale = self._teacher(tensordict)
        s_loc, s_scale = self._student(tensordict)
        if self.bc_type == "mse":
            return ((s_loc - t_loc) ** 2).mean()
        return gaussian_kl(t_loc, t_scale, s_loc, s_scale).sum(-1).mean()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = super().forward(tensordict) if self.ppo_coeff > 0 else TensorDict({})
        for key in ("loss_objective", "loss_critic", "loss_entropy"):
            if key in out.keys():
                out.set(key, out.get(key) * self.ppo_coeff)
        coef = self.bc_schedule(int(self.schedule_step))
        distance = self.bc_distance(tensordict)
        out.set("loss_bc", coef * distance)
        out.set("bc_distance", distance.detach())
        out.set("bc_coef", torch.tensor(coef))
        return out
