"""Losses of the motion generators: flow matching (stage 3), its DDPM and autoregressive baselines."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.objectives import LossModule

from physiflow.losses.common import masked_mean_square
from physiflow.modules.chunking import world_to_frame
from physiflow.robot.conventions import axis_angle_to_quat, matrix_to_rot6d, quat_to_matrix, rot6d_to_matrix


@dataclass(frozen=True)
class StateNoise:
    """Perturbation of the conditioning state in training, so that a generator learns to return to the data
    from where its own plans drift in closed loop (DART's idea, applied to the planner's input).

    A sample's heading-frame state gets Gaussian offsets of the joints (``joints``, rad), the pelvis height
    (``height``, m) and the tilt (``tilt``, rad, about the heading frame's x and y axes); its target frames keep
    the same offsets scaled by ``1 - k / H`` at frame ``k``, so the chunk returns to the true motion by its
    last frame. ``fraction``: the share of samples perturbed. All zero: off (the paper's training).
    """

    joints: float = 0.0
    height: float = 0.0
    tilt: float = 0.0
    fraction: float = 1.0

    def __post_init__(self):
        for name in ("joints", "height", "tilt"):
            if getattr(self, name) < 0:
                raise ValueError(f"StateNoise.{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.fraction <= 1.0:
            raise ValueError(f"StateNoise.fraction must be in [0, 1], got {self.fraction}")

    @property
    def enabled(self) -> bool:
        return self.fraction > 0 and (self.joints > 0 or self.height > 0 or self.tilt > 0)


def perturb_state(state: torch.Tensor, motion: torch.Tensor, noise: StateNoise, *,
                  previous: torch.Tensor | None = None, generator: torch.Generator | None = None,
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """``(state [B, 38], motion [B, H, 38], previous [B, K, 38] or None)`` in the state's heading frame, perturbed
    as :class:`StateNoise` says; the frames before the state (``previous``, motion context) carry the state's
    whole offset, so that the motion's velocity is left as it is; xy is left as it is, and everything is
    re-expressed in the perturbed state's own heading frame (as a planner's input always is)."""
    batch, horizon = motion.shape[:2]
    past = 0 if previous is None else previous.shape[1]

    def normal(*shape):
        return torch.randn(*shape, generator=generator, dtype=state.dtype).to(state.device)

    rows = (torch.rand(batch, generator=generator) < noise.fraction).to(state.device, state.dtype)[:, None]
    joints, height = noise.joints * normal(batch, state.shape[-1] - 9) * rows, noise.height * normal(batch, 1) * rows
    tilt = torch.cat([noise.tilt * normal(batch, 2), torch.zeros(batch, 1, dtype=state.dtype,
                                                                 device=state.device)], -1) * rows
    decay = 1.0 - torch.arange(1, horizon + 1, dtype=state.dtype, device=state.device) / horizon  # [H]
    weights = torch.cat([torch.ones(past + 1, dtype=state.dtype, device=state.device), decay])[None, :, None]
    frames = torch.cat([*([] if previous is None else [previous]), state[:, None], motion], dim=1)  # [B, K+1+H, 38]
    turn = quat_to_matrix(axis_angle_to_quat(weights * tilt[:, None]))
    rotation = matrix_to_rot6d(turn @ rot6d_to_matrix(frames[..., 3:9]))
    out = torch.cat([frames[..., :2], frames[..., 2:3] + weights * height[:, None], rotation,
                     frames[..., 9:] + weights * joints[:, None]], dim=-1)
    out = world_to_frame(out, out[:, past])  # a tilt turns the heading at second order: back to the state's own
    return out[:, past], out[:, past + 1 :], None if previous is None else out[:, :past]


def perturbed_samples(data: TensorDictBase, noise: StateNoise, *, seed: int = 0) -> TensorDictBase:
    """A copy of motion-chunk samples (``"state" [N, 38]``, ``"motion" [N, H, 38]``) as a loss with ``noise``
    trains on them: what a generator's normaliser is fitted to (``fit_normalizer``), so that the corrections
    towards the true motion are standardised like the motion itself."""
    state, motion, previous = perturb_state(data["state"], data["motion"], noise, previous=data.get("previous", None),
                                            generator=torch.Generator().manual_seed(seed))
    perturbed = {"state": state, "motion": motion, **({} if previous is None else {"previous": previous})}
    return data.clone().update(perturbed)


class MotionChunkLoss(LossModule):
    """Shared keys: ``z_vl [B, 256]``, ``state [B, 38]``, ``motion [B, H, 38]``, ``motion_mask [B, H]`` and, for
    a model with motion context (``config.context_frames = K > 0``), ``previous [B, K, 38]``.

    ``state_noise``: a :class:`StateNoise` applied to every training batch (None: off). ``context_dropout``: the
    share of training samples whose frame before the state is replaced by the state itself (at rest, as at an
    episode's start), so that a motion-context model cannot rely on copying the velocity alone.
    ``latent_dropout``: the share of training samples whose latent is replaced by zeros, the null latent that
    classifier-free guidance contrasts with (``MotionGeneratorConfig.guidance_scale``). ``latent_noise``: the
    standard deviation of Gaussian noise added to every training latent (its own units; before the dropout), so
    that the motion a latent decides does not hang on its exact value, as an intent's estimate will not have it."""

    @dataclass
    class _AcceptedKeys:
        """Configurable keys (``set_keys``): latent, state, target motion chunk and its validity mask."""

        z_vl: str = "z_vl"
        state: str = "state"
        motion: str = "motion"
        motion_mask: str = "motion_mask"
        previous: str = "previous"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    out_keys: tuple[str, ...] = ()  # what forward returns (each subclass)

    def __init__(self, model, *, state_noise: StateNoise | None = None, context_dropout: float = 0.0,
                 latent_dropout: float = 0.0, latent_noise: float = 0.0):
        super().__init__()
        for name, share in (("context_dropout", context_dropout), ("latent_dropout", latent_dropout)):
            if not 0.0 <= share <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {share}")
        if not latent_noise >= 0.0:
            raise ValueError(f"latent_noise must be >= 0, got {latent_noise}")
        if context_dropout and not model.config.context_frames:
            raise ValueError("context_dropout needs a model with motion context (context_frames > 0)")
        self.model = model
        self.state_noise, self.context_dropout, self.latent_dropout = state_noise, context_dropout, latent_dropout
        self.latent_noise = latent_noise

    @property
    def in_keys(self) -> list:
        """The input keys (after ``set_keys``); ``motion_mask`` is optional (all frames valid); ``previous``
        only for a model with motion context."""
        k = self.tensor_keys
        return [k.z_vl, k.state, k.motion, k.motion_mask, *([k.previous] if self.model.config.context_frames else [])]

    def _inputs(self, td: TensorDictBase):
        """``(z, state, motion, mask, previous)`` of a batch (``previous`` None without motion context), with
        the state noise applied in training."""
        k = self.tensor_keys
        motion = td.get(k.motion)
        mask = td.get(k.motion_mask, None)
        if mask is None:
            mask = torch.ones(motion.shape[:-1], dtype=torch.bool, device=motion.device)
        state = td.get(k.state)
        previous = td.get(k.previous) if self.model.config.context_frames else None
        if self.training and self.context_dropout > 0:
            rest = torch.rand(state.shape[0], device=state.device) < self.context_dropout
            previous = torch.where(rest[:, None, None], state[:, None].expand_as(previous), previous)
        if self.training and self.state_noise is not None and self.state_noise.enabled:
            state, motion, previous = perturb_state(state, motion, self.state_noise, previous=previous)
        z = td.get(k.z_vl)
        if self.training and self.latent_noise > 0:
            z = z + self.latent_noise * torch.randn_like(z)
        if self.training and self.latent_dropout > 0:
            dropped = torch.rand(z.shape[0], device=z.device) < self.latent_dropout
            z = torch.where(dropped[:, None], torch.zeros_like(z), z)
        return z, state, motion, mask, previous


class FlowMatchingLoss(MotionChunkLoss):
    """Conditional flow matching: ``t ~ Beta(1.5, 1)``, ``x_t = t eps + (1 - t) m``, target ``eps - m``.

    Masked MSE between the model's velocity and the target: padding frames of short windows are zeroed
    before noising (their values cannot leak through attention) and excluded from the mean.
    Returns ``loss_flow`` and the detached ``t_mean`` and ``target_rms``.
    """

    out_keys = ("loss_flow", "t_mean", "target_rms")

    def __init__(self, model, *, alpha: float = 1.5, beta: float = 1.0, state_noise: StateNoise | None = None,
                 context_dropout: float = 0.0, latent_dropout: float = 0.0, latent_noise: float = 0.0):
        super().__init__(model, state_noise=state_noise, context_dropout=context_dropout,
                         latent_dropout=latent_dropout, latent_noise=latent_noise)
        self.time_distribution = torch.distributions.Beta(torch.tensor(alpha), torch.tensor(beta))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        z, state, motion, mask, previous = self._inputs(tensordict)
        m = self.model.normalize_motion(motion, state) * mask[..., None]  # padding frames carry no data: zero
        t = self.time_distribution.sample((m.shape[0],)).to(m)
        eps = self.model.prior_noise(torch.randn_like(m))
        path = self.model.path
        target = path.velocity_target(m, eps)
        error = self.model.velocity(path.interpolate(m, eps, t), t, z, state, previous) - target
        return TensorDict({"loss_flow": masked_mean_square(error, mask), "t_mean": t.mean().detach(),
                           "target_rms": target.detach().square().mean().sqrt()})


class DDPMLoss(MotionChunkLoss):
    """Epsilon-prediction loss of :class:`~physiflow.modules.flow.MotionDDPM` (uniform step ``k``)."""

    out_keys = ("loss_ddpm",)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        z, state, motion, mask, previous = self._inputs(tensordict)
        m = self.model.normalize_motion(motion, state)
        k = torch.randint(0, self.model.diffusion_steps, (m.shape[0],), device=m.device)
        alpha_bar = self.model.alpha_bar[k][:, None, None]
        eps = torch.randn_like(m)
        x_k = alpha_bar.sqrt() * m + (1 - alpha_bar).sqrt() * eps
        error = self.model.epsilon(x_k, k, z, state, previous) - eps
        return TensorDict({"loss_ddpm": masked_mean_square(error, mask)})


class AutoregressiveLoss(MotionChunkLoss):
    """Teacher-forced next-frame regression of :class:`~physiflow.modules.flow.MotionAutoregressive`."""

    out_keys = ("loss_ar",)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        z, state, motion, mask, previous = self._inputs(tensordict)
        error = (self.model.predict_teacher_forced(z, state, motion, previous)
                 - self.model.normalize_motion(motion, state))
        return TensorDict({"loss_ar": masked_mean_square(error, mask)})
