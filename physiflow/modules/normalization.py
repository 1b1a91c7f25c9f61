"""Running observation normalisation stored with the weights (buffers in the state dict)."""

from __future__ import annotations

import torch
from torch import nn


class RunningNorm(nn.Module):
    """``(x - mean) / max(std, std_floor)``, clipped to ``±clip``, with statistics updated from batches.

    The statistics change only through :meth:`update` (called once per collected batch by the trainer),
    never in ``forward``: PPO epochs that revisit a batch, evaluation and a teacher queried for labels
    leave them alone. A floor on the standard deviation keeps nearly constant inputs (gravity z, a fixed
    reference joint) from amplifying noise.

    Args:
        size: feature dimension (last axis).
        std_floor: smallest standard deviation used for scaling.
        clip: bound of the normalised output (the output is clipped, not the stored statistics).
    """

    def __init__(self, size: int, *, std_floor: float = 0.05, clip: float = 10.0):
        super().__init__()
        self.std_floor, self.clip = std_floor, clip
        self.register_buffer("mean", torch.zeros(size, dtype=torch.float64))
        self.register_buffer("var", torch.ones(size, dtype=torch.float64))
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        """Merge the batch statistics of ``x [..., size]`` (Chan et al.'s parallel algorithm)."""
        x = x.detach().reshape(-1, x.shape[-1]).to(torch.float64)
        if x.shape[0] == 0:
            return
        batch_mean, batch_var, n = x.mean(0), x.var(0, unbiased=False), x.shape[0]
        total = self.count + n
        delta = batch_mean - self.mean
        self.mean += delta * n / total
        self.var.copy_((self.var * self.count + batch_var * n + delta**2 * self.count * n / total) / total)
        self.count.copy_(total)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        std = self.var.sqrt().clamp_min(self.std_floor)
        out = (x - self.mean.to(x.dtype)) / std.to(x.dtype)
        return out.clamp(-self.clip, self.clip)
