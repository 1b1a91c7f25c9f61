"""The LeVERB-style baseline's low level: the latent verb ``z_vl`` and proprioception straight to actions.

LeVERB (the paper's baseline) has no motion plan between the vision-language latent and the whole-body
controller. :class:`LatentVerbPolicy` maps ``cat(z_vl [D], proprioception history [history * 93])`` to 29
absolute joint targets; it is trained by DAgger (:mod:`physiflow.trainers.leverb`) and runs inside a
:class:`~physiflow.modules.hierarchy.HierarchicalPolicy` with ``planner=None`` and a
:class:`~physiflow.modules.hierarchy.LatentVerbController`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from torch import nn

from physiflow.envs.config import PROPRIO_DIM, ControlConfig
from physiflow.modules.checkpoint import config_from_dict, load_weights, read_checkpoint_config, save_checkpoint
from physiflow.modules.normalization import RunningNorm
from physiflow.modules.tracker import mlp
from physiflow.robot.conventions import NUM_JOINTS


@dataclass
class LatentVerbConfig:
    """Sizes of the baseline policy."""

    latent_dim: int = 256
    proprio_dim: int = ControlConfig.history * PROPRIO_DIM  # the scene's proprioception history
    hidden: tuple[int, ...] = (512, 256, 128)
    action_dim: int = NUM_JOINTS


class LatentVerbPolicy(nn.Module):
    """``[B, latent + proprio] -> [B, 29]`` joint targets, with input normalisation stored in the weights."""

    def __init__(self, config: LatentVerbConfig | None = None):
        super().__init__()
        self.config = c = config or LatentVerbConfig()
        self.norm = RunningNorm(c.latent_dim + c.proprio_dim)
        self.net = mlp(c.latent_dim + c.proprio_dim, c.hidden, c.action_dim)
        self.register_buffer("action_offset", torch.zeros(c.action_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        expected = self.config.latent_dim + self.config.proprio_dim
        if x.shape[-1] != expected:
            raise ValueError(f"LatentVerbPolicy input must have {expected} features (z_vl + proprio), "
                             f"got {tuple(x.shape)}")
        return self.action_offset + self.net(self.norm(x))

    @torch.no_grad()
    def update_normalizer(self, inputs: torch.Tensor) -> None:
        """Fold a batch of inputs ``[N, latent_dim + proprio_dim]`` into the running input statistics."""
        self.norm.update(inputs)

    def save(self, path: str | Path) -> Path:
        return save_checkpoint(self, path, kind="LatentVerbPolicy", config=asdict(self.config))

    @classmethod
    def load(cls, path: str | Path, *, device: str | torch.device = "cpu") -> LatentVerbPolicy:
        """A policy saved by :meth:`save`, in eval mode on ``device``."""
        raw, _ = read_checkpoint_config(path, kind="LatentVerbPolicy")
        return load_weights(cls(config_from_dict(LatentVerbConfig, raw, source=path)), path).to(device).eval()
