"""Pieces every loss shares."""

from __future__ import annotations

import torch
from torch.distributions import Normal, kl_divergence


def gaussian_kl(mu_q: torch.Tensor, sigma_q: torch.Tensor, mu_p: torch.Tensor, sigma_p: torch.Tensor) -> torch.Tensor:
    """``KL(N(mu_q, sigma_q^2) || N(mu_p, sigma_p^2))`` per dimension, ``[..., D]`` (torch.distributions')."""
    return kl_divergence(Normal(mu_q, sigma_q), Normal(mu_p, sigma_p))


def total_loss(out) -> torch.Tensor:
    """The sum of a loss module's ``loss_*`` entries (TorchRL's convention: every other entry is a metric)."""
    return sum(v for k, v in out.items() if k.startswith("loss_"))


def masked_mean_square(error: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``error**2 [B, H, F]`` over the valid frames (``mask [B, H]``) and the features."""
    weights = mask.to(error.dtype)[..., None]
    return (error.square() * weights).sum() / (weights.sum() * error.shape[-1]).clamp_min(1.0)
