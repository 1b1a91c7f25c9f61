"""``GoalPointer``: where the object an instruction names lies in the ego view, and so in the room.

The readout (:mod:`physiflow.modules.readout`) reads the goal of a walk out of the intent's features. On new
scenes it places it 0.3-0.6 m off, and farther once the robot leaves the paths its training views were taken on;
the walks need it within about 0.2 m. A camera on a body whose pose the robot knows gives that geometry for free:
the object's image position, the ray through it and the height the object stands at fix its place. The pointer
learns only the image position (a text-conditioned spatial softmax, :class:`~physiflow.modules.vision.
KeypointVisionTower` with one keypoint, and whether the object is in view); :meth:`GoalPointer.locate` does the
rest with the ego camera's pose from the robot's measured state
(:func:`~physiflow.envs.scene_layout.ego_camera_poses`, :func:`~physiflow.envs.scene_layout.image_point_on_plane`).

``GoalPointer(ego [B, S, S, 3] uint8, input_ids [B, L]) -> {"uv": [B, 2], "visible_logit": [B]}``; the
instruction's words are embedded by the built-in word tokenizer's vocabulary (mean of the word embeddings), which
is what conditions the tower: the scenes' distractors never share the named object's colour.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from physiflow.envs.scene_layout import (
    EGO_FOVY_DEG,
    EGO_PITCH_DEG,
    ITEM_CENTRE_HEIGHT,
    ego_camera_poses,
    image_point_on_plane,
    set_camera,
)
from physiflow.modules.checkpoint import config_from_dict, load_weights, read_checkpoint_config, save_checkpoint
from physiflow.modules.intent import preprocess_images
from physiflow.modules.tokenizer import PAD, WordTokenizer
from physiflow.modules.vision import KeypointTowerConfig, KeypointVisionTower
from physiflow.motion.synth import SEAT_HEIGHT_RANGE_M
from physiflow.motion.tasks import TASKS, goal_in_heading_frame, task_spec
from physiflow.robot.conventions import quat_yaw, unpack_state
from physiflow.robot.g1 import EGO_CAMERA, load_g1_model


@dataclass
class GoalPointerConfig:
    """Sizes of :class:`GoalPointer` and the ego camera it reads (``image_size``, ``ego_pitch_deg``,
    ``ego_fovy_deg``: the scenes' views it is trained on)."""

    channels: int = 32
    embed_dim: int = 32
    vocab_size: int = dataclasses.field(default_factory=lambda: WordTokenizer().vocab_size)
    image_size: int = 96
    ego_pitch_deg: float = EGO_PITCH_DEG
    ego_fovy_deg: float = EGO_FOVY_DEG

    def __post_init__(self):
        for name in ("channels", "embed_dim", "vocab_size", "image_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"GoalPointerConfig.{name} must be >= 1, got {getattr(self, name)}")


def object_heights(task: torch.Tensor) -> np.ndarray:
    """``[B]`` the height (m) of the point of the object each task (ids ``[B]``) names: a chair's seat (the middle
    of the seats' range) or an item's centre (:func:`~physiflow.envs.scene_layout.goal_object_point`)."""
    seated = np.array([task_spec(t).seated for t in TASKS])[task.cpu().numpy()]
    return np.where(seated, float(np.mean(SEAT_HEIGHT_RANGE_M)), ITEM_CENTRE_HEIGHT)


class GoalPointer(nn.Module):
    """See the module docstring."""

    def __init__(self, config: GoalPointerConfig | None = None):
        super().__init__()
        self.config = c = config or GoalPointerConfig()
        self.words = nn.EmbeddingBag(c.vocab_size, c.embed_dim, mode="mean", padding_idx=PAD)
        self.tower = KeypointVisionTower(KeypointTowerConfig(channels=c.channels, keypoints=1),
                                         condition_dim=c.embed_dim)
        self.visibility = nn.Linear(c.channels, 1)
        self.tokenizer = WordTokenizer()
        self._camera_model = None

    def forward(self, ego: torch.Tensor, input_ids: torch.Tensor) -> dict[str, torch.Tensor]:
        if input_ids.ndim != 2 or input_ids.shape[0] != ego.shape[0]:
            raise ValueError(f"input_ids: expected [{ego.shape[0]}, L] token ids, got {tuple(input_ids.shape)}")
        images = preprocess_images(ego, size=self.config.image_size, key="ego")
        point = self.tower(images, self.words(input_ids))[:, 0]  # [B, 2 + channels]
        return {"uv": point[:, :2], "visible_logit": self.visibility(point[:, 2:])[:, 0]}

    def point(self, ego: torch.Tensor, texts, state: torch.Tensor, task: torch.Tensor) -> dict[str, torch.Tensor]:
        """On raw inputs (uint8 ``ego [B, S, S, 3]``, ``B`` instructions, states ``[B, 38]``, task ids ``[B]``):
        the named object's ``"place" [B, 2]`` in the robot's heading frame (:meth:`locate`) and whether it is
        ``"visible" [B]`` (bool)."""
        texts = texts.tolist() if hasattr(texts, "tolist") else list(texts)
        device = next(self.parameters()).device
        out = self(ego.to(device), self.tokenizer(texts)["input_ids"].to(device))
        return {"place": self.locate(out["uv"], state, task), "visible": out["visible_logit"] > 0}

    def camera_model(self):
        """The G1 model with the ego camera this pointer reads (built once)."""
        if self._camera_model is None:
            self._camera_model = load_g1_model()
            set_camera(self._camera_model, EGO_CAMERA, pitch_deg=self.config.ego_pitch_deg,
                       fovy_deg=self.config.ego_fovy_deg)
        return self._camera_model

    def locate(self, uv: torch.Tensor, state: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        """Where the pointed object is in the robot's heading frame, ``[B, 2]`` (m), from its image positions
        ``uv [B, 2]``, the robot's 38-d states ``[B, 38]`` (world frame) and the task ids ``[B]`` (which say how
        high the object's point is, :func:`object_heights`)."""
        s = unpack_state(state.detach().double().cpu())
        qpos = torch.cat([s.root_pos, s.root_quat, s.joint_pos], dim=-1).numpy()
        cam_pos, cam_mat = ego_camera_poses(self.camera_model(), qpos)
        world = image_point_on_plane(uv.detach().double().cpu().numpy(), cam_pos, cam_mat, self.config.ego_fovy_deg,
                                     object_heights(task))
        local = goal_in_heading_frame(world[:, :2], s.root_pos.numpy(), quat_yaw(s.root_quat).numpy())
        return torch.as_tensor(local, dtype=uv.dtype, device=uv.device)

    def save(self, path: str | Path) -> Path:
        return save_checkpoint(self, path, kind="GoalPointer", config=dataclasses.asdict(self.config))

    @classmethod
    def load(cls, path: str | Path, *, device: str | torch.device = "cpu") -> GoalPointer:
        config, _ = read_checkpoint_config(path, kind="GoalPointer")
        return load_weights(cls(config_from_dict(GoalPointerConfig, config, source=path)), path).to(device).eval()
