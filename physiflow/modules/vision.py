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

import math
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


GROUND_FEATURES = 5
"""Size of :func:`ego_ground_features`' output: the ray's direction (3) and its ground point (2)."""
HORIZON_MARGIN_DEG = 5.0
"""A ray that dips less than this below the horizon (or looks above it) gets the ground point of a ray that dips
this much (about 11 camera heights away: beyond any of the scenes' rooms), so that the feature stays finite."""


def ego_ground_features(uv: torch.Tensor, *, pitch_deg: float, fovy_deg: float) -> torch.Tensor:
    """Where image positions of a body-mounted camera look, in the robot's heading frame (x forward, y left, z up;
    the body upright): the inverse of :func:`~physiflow.envs.scene_layout.image_coordinates` for a camera pitched
    ``pitch_deg`` down with vertical field of view ``fovy_deg`` (square image).

    ``uv [..., 2]`` (x to the right, y down, in [-1, 1]) -> ``[..., 5]``: the unit ray ``(x, y, z)`` and the
    point ``(x, y)`` where it meets a floor one camera height below the camera (scale by the camera's height over
    a plane to get metres; see :data:`HORIZON_MARGIN_DEG` for rays near or above the horizon).
    """
    if uv.shape[-1] != 2:
        raise ValueError(f"uv: expected [..., 2] image positions, got {tuple(uv.shape)}")
    pitch, half = math.radians(pitch_deg), math.tan(math.radians(fovy_deg) / 2)
    right, up = uv[..., 0] * half, -uv[..., 1] * half  # along the camera's right and up, one unit forward
    forward = math.cos(pitch) + up * math.sin(pitch)
    down = math.sin(pitch) - up * math.cos(pitch)
    ray = torch.stack([forward, -right, -down], dim=-1)
    ray = ray / ray.norm(dim=-1, keepdim=True)
    flat = ray[..., :2].norm(dim=-1).clamp_min(1e-6)
    dip = torch.maximum(-ray[..., 2], flat * math.tan(math.radians(HORIZON_MARGIN_DEG)))
    return torch.cat([ray, ray[..., :2] / dip[..., None]], dim=-1)
