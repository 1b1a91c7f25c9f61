"""Losses of the motion generators: flow matching (stage 3), its DDPM and autoregressive baselines."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.objectives import LossModule

from physiflow.losses.common import masked_mean_square


class MotionChunkLoss(LossModule):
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

    out_keys: tuple[str, ...] = ()  # what forward returns (each subclass)

    def __init__(self, model):
        super().__init__()
        self.model = model

    @property
    def in_keys(self) -> list:
        """The input keys (after ``set_keys``); ``motion_mask`` is optional (all frames valid)."""
        k = self.tensor_keys
        return [k.z_vl, k.state, k.motion, k.motion_mask]

    def _inputs(self, td: TensorDictBase):
        k = self.tensor_keys
        motion = td.get(k.motion)
        mask = td.get(k.motion_mask, None)
        if mask is None:
            mask = torch.ones(motion.shape[:-1], dtype=torch.bool, device=motion.device)
        return td.get(k.z_vl), td.get(k.state), motion, mask


class FlowMatchingLoss(MotionChunkLoss):
    """Conditional flow matching: ``t ~ Beta(1.5, 1)``, ``x_t = t eps + (1 - t) m``, target ``eps - m``.

    Masked MSE between the model's velocity and the target: padding frames of short windows are zeroed
    before noising (their values cannot leak through attention) and excluded from the mean.
    Returns ``loss_flow`` and the detached ``t_mean`` and ``target_rms``.
    """

    out_keys = ("loss_flow", "t_mean", "target_rms")

    def __init__(self, model, *, alpha: float = 1.5, beta: float = 1.0):
        super().__init__(model)
        self.time_distribution = torch.distributions.Beta(torch.tensor(alpha), torch.tensor(beta))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        z, state, motion, mask = self._inputs(tensordict)
        m = self.model.normalize_motion(motion, state) * mask[..., None]  # padding frames carry no data: zero
        t = self.time_distribution.sample((m.shape[0],)).to(m)
        eps = self.model.prior_noise(torch.randn_like(m))
        path = self.model.path
        target = path.velocity_target(m, eps)
        error = self.model.velocity(path.interpolate(m, eps, t), t, z, state) - target
        return TensorDict({"loss_flow": masked_mean_square(error, mask), "t_mean": t.mean().detach(),
                           "target_rms": target.detach().square().mean().sqrt()})


class DDPMLoss(MotionChunkLoss):
    """Epsilon-prediction loss of :class:`~physiflow.modules.flow.MotionDDPM` (uniform step ``k``)."""

    out_keys = ("loss_ddpm",)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        z, state, motion, mask = self._inputs(tensordict)
        m = self.model.normalize_motion(motion, state)
        k = torch.randint(0, self.model.diffusion_steps, (m.shape[0],), device=m.device)
        alpha_bar = self.model.alpha_bar[k][:, None, None]
        eps = torch.randn_like(m)
        x_k = alpha_bar.sqrt() * m + (1 - alpha_bar).sqrt() * eps
        error = self.model.epsilon(x_k, k, z, state) - eps
        return TensorDict({"loss_ddpm": masked_mean_square(error, mask)})


class AutoregressiveLoss(MotionChunkLoss):
    """Teacher-forced next-frame regression of :class:`~physiflow.modules.flow.MotionAutoregressive`."""

    out_keys = ("loss_ar",)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        z, state, motion, mask = self._inputs(tensordict)
        error = self.model.predict_teacher_forced(z, state, motion) - self.model.normalize_motion(motion, state)
        return TensorDict({"loss_ar": masked_mean_square(error, mask)})
