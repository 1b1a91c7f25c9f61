"""``KeypointVisionTower``: a small vision tower that localises what the instruction names.

An alternative to the SigLIP vision tower for CPU-sized models (``IntentCVAEConfig.vision_tower="keypoints"``):
a convolutional stack over the image and two coordinate channels (CoordConv), modulated by the instruction's
text feature (FiLM: a per-channel scale and shift), ends in ``K`` heat maps; a spatial softmax turns each into
an expected image position (spatial-softmax keypoints) and the feature it pools. "Where is the red box" is then
one keypoint's position: the inductive bias that a patch transformer trained from scratch on a few thousand
scenes lacks.

Shapes: ``images [B, 3, S, S]`` float in [-1, 1], ``condition [B, C_text]`` -> tokens ``[B, K, channels + 2]``
(each keypoint's ``(x, y)`` in [-1, 1], x to the right and y down the image, then its pooled feature).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn


@dataclass
class KeypointTowerConfig:
    """Sizes of :class:`KeypointVisionTower`."""

    channels: int = 32
    keypoints: int = 16

    def __post_init__(self):
        for name in ("channels", "keypoints"):
            if getattr(self, name) < 1:
                raise ValueError(f"KeypointTowerConfig.{name} must be >= 1, got {getattr(self, name)}")


def coordinate_grid(height: int, width: int, *, device=None, dtype=None) -> torch.Tensor:
    """``[2, H, W]``: each pixel centre's ``(x, y)`` in [-1, 1]."""
    ys = torch.linspace(-1.0, 1.0, height, device=device, dtype=dtype)
    xs = torch.linspace(-1.0, 1.0, width, device=device, dtype=dtype)
    grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([grid_x, grid_y])


class KeypointVisionTower(nn.Module):
    """See the module docstring. ``condition_dim``: the size of the conditioning (text) feature."""

    def __init__(self, config: KeypointTowerConfig | None = None, *, condition_dim: int):
        super().__init__()
        self.config = c = config or KeypointTowerConfig()
        self.stem = nn.Sequential(nn.Conv2d(5, 16, 5, stride=2, padding=2), nn.GELU(),
                                  nn.Conv2d(16, c.channels, 3, stride=2, padding=1), nn.GELU(),
                                  nn.Conv2d(c.channels, c.channels, 3, padding=1))
        self.film = nn.Linear(condition_dim, 2 * c.channels)
        nn.init.zeros_(self.film.weight)
        nn.init.zeros_(self.film.bias)  # starts as the identity modulation
        self.head = nn.Sequential(nn.GELU(), nn.Conv2d(c.channels, c.channels, 3, padding=1), nn.GELU())
        self.heatmaps = nn.Conv2d(c.channels, c.keypoints, 1)

    @property
    def hidden_size(self) -> int:
        """The size of each output token (``channels + 2``)."""
        return self.config.channels + 2

    def forward(self, images: torch.Tensor, condition: torch.Tensor) -> torch.Tensor:
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"images: expected [B, 3, S, S], got {tuple(images.shape)}")
        batch, _, height, width = images.shape
        coords = coordinate_grid(height, width, device=images.device, dtype=images.dtype)
        x = self.stem(torch.cat([images, coords.expand(batch, -1, -1, -1)], dim=1))
        gamma, beta = self.film(condition).chunk(2, dim=-1)
        features = self.head(x * (1 + gamma[..., None, None]) + beta[..., None, None])  # [B, C, h, w]
        attention = F.softmax(self.heatmaps(features).flatten(2), dim=-1)  # [B, K, h * w]
        grid = coordinate_grid(*features.shape[-2:], device=images.device, dtype=images.dtype).flatten(1)  # [2, hw]
        positions = attention @ grid.T  # [B, K, 2]
        pooled = attention @ features.flatten(2).transpose(1, 2)  # [B, K, C]
        return torch.cat([positions, pooled], dim=-1)
