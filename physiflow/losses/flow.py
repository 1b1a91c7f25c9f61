"""Losses of the motion generators: flow matching (stage 3), its DDPM and autoregressive baselines."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.objectives import LossModule


class _MotionLoss(LossModule):
    """Shared keys: ``z_vl [B, 256]``, ``state [B, 38]``, ``motion [B, H, 38]``, ``motion_mask [B, H]``."""

    @dataclass
    class _AcceptedKeys:
        """Configurable keys (``set_keys``): latent, state, target motion chunk and its validity mask."""

        z_vl: str = "z_vl"
        state: str = "state"
        motion: str = "motion"
        motion_mask: str = "motion_mask"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    def __init__(self, model):
        super().__init__()
        self.model = model

    def _inputs(self, td: TensorDictBase):
        k = self.tensor_keys
        motion = td.get(k.motion)
        mask = td.get(k.motion_mask, None)
        if mask is None:
            mask = torch.ones(motion.shape[:-1], dtype=torch.bool, device=motion.device)
        return td.get(k.z_vl), td.get(k.state), motion, mask

    @staticmethod
    def masked_mse(error: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Mean of ``error**2`` over valid frames (``mask [B, H]``) and features."""
        weights = mask.to(error.dtype)[..., None]
        return (error.square() * weights).sum() / (weights.sum() * error.shape[-1]).clamp_min(1.0)


class FlowMatchingLoss(_MotionLoss):
    """Conditional flow matching: ``t ~ Beta(1.5, 1)``, ``x_t = t eps + (1 - t) m``, target ``eps - m``.

    Masked MSE between the model's velocity and the target: padding frames of short windows are zeroed
    before noising (their values cannot leak through attention) and excluded from the mean.
    Returns ``loss_flow`` and the detached ``t_mean`` and ``target_rms``.
    """

    def __init__(self, model, *, alpha: float = 1.5, beta: float = 1.0):
        super().__init__(model)
        self.time_distribution = torch.distributions.Beta(torch.tensor(alpha), torch.tensor(beta))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        z, state, motion, mask = self._inputs(tensordict)
        m = self.model.normalizer.motion(motion, state) * mask[..., None]  # padding frames carry no data: zero
        t = self.time_distribution.sample((m.shape[0],)).to(m)
        eps = self.model.prior_noise(torch.randn_like(m))
        x_t = t[:, None, None] * eps + (1 - t[:, None, None]) * m
        target = eps - m
        error = self.model.velocity(x_t, t, z, state) - target
        return TensorDict({"loss_flow": self.masked_mse(error, mask), "t_mean": t.mean().detach(),
                           "target_rms": target.detach().square().mean().sqrt()})


class DDPMLoss(_MotionLoss):
    """Epsilon-prediction loss of :class:`~physiflow.modules.flow.MotionDDPM` (uniform step ``k``)."""

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        z, state, motion, mask = self._inputs(tensordict)
        m = self.model.normalizer.motion(motion, state)
        k = torch.randint(0, self.model.diffusion_steps, (m.shape[0],), device=m.device)
        alpha_bar = self.model.alpha_bar[k][:, None, None]
        eps = torch.randn_like(m)
        x_k = alpha_bar.sqrt() * m + (1 - alpha_bar).sqrt() * eps
        error = self.model.epsilon(x_k, k, z, state) - eps
        return TensorDict({"loss_ddpm": self.masked_mse(error, mask)})


class AutoregressiveLoss(_MotionLoss):
    """Teacher-forced next-frame regression of :class:`~physiflow.modules.flow.MotionAutoregressive`."""

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        z, state, motion, mask = self._inputs(tensordict)
        error = self.model.predict_teacher_forced(z, state, motion) - self.model.normalizer.motion(motion, state)
        return TensorDict({"loss_ar": self.masked_mse(error, mask)})
