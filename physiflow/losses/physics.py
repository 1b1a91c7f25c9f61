"""Stage 4: physics-aware fine-tuning of the flow model through the frozen student tracker."""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import LossModule

from physiflow.envs.tracking import reference_features, state_anchor_error
from physiflow.losses.common import masked_mean_square
from physiflow.losses.flow import FlowMatchingLoss, MotionChunkLoss, StateNoise
from physiflow.modules.tracker import MotionTracker
from physiflow.robot.kinematics import TorchForwardKinematics


class PhysicsAwareFinetuneLoss(LossModule):
    """Flow matching + the frozen tracker's action error on generated motion (the paper's stage 4).

    The flow model samples a chunk with gradients (``sample_steps`` Euler steps); the first ``frames``
    frames become the tracker's reference features (and, for a tracker trained with it, its anchor error
    with the robot taken to be at the conditioning state); the frozen student tracker maps them, with the
    recorded proprioception (key ``proprio``, ``[B, history * 93]``), to actions. The error against the
    tracker's actions on the ground-truth reference is back-propagated through the tracker into the flow
    model. ``state_noise`` perturbs the flow-matching term's states (:class:`~physiflow.losses.flow.StateNoise`).
    The loss holds a frozen copy of the tracker's deterministic student (no gradient reaches its parameters,
    and the caller's tracker is left as it is).
    Returns ``loss_flow``, ``loss_tracking`` and the detached ``action_rmse``.
    """

    out_keys = ("loss_flow", "loss_tracking", "action_rmse")

    @dataclass
    class _AcceptedKeys(MotionChunkLoss._AcceptedKeys):
        """Adds ``proprio``: the tracker's proprioception history recorded with the sample."""

        proprio: str = "proprio"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    def __init__(self, flow, tracker: MotionTracker, *, flow_weight: float = 1.0, tracking_weight: float = 1.0,
                 sample_steps: int = 4, frames: int = 5, state_noise: StateNoise | None = None):
        super().__init__()
        if getattr(flow.config, "frame_stride", 1) != 1:
            raise ValueError(f"flow: stage 4 needs consecutive motion frames (frame_stride=1), the model has "
                             f"frame_stride={flow.config.frame_stride}")
        self.flow = flow
        self.student = copy.deepcopy(tracker).requires_grad_(False).eval().deterministic_student()
        self.student_key = tracker.student_key
        self.anchor_mode = tracker.config.anchor_observation
        self.kinematics = TorchForwardKinematics() if self.anchor_mode != "none" else None
        self.flow_loss = FlowMatchingLoss(flow, state_noise=state_noise)
        self.flow_weight, self.tracking_weight = flow_weight, tracking_weight
        self.sample_steps, self.frames = sample_steps, frames

    @property
    def in_keys(self) -> list:
        """The flow-matching keys and ``proprio`` (after ``set_keys``)."""
        return [*self.flow_loss.in_keys, self.tensor_keys.proprio]

    def set_keys(self, **kwargs):
        super().set_keys(**kwargs)
        self.flow_loss.set_keys(**{k: v for k, v in kwargs.items() if k != "proprio"})
        return self

    def _actions(self, proprio: torch.Tensor, state: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        features = reference_features(state, frames)
        parts = [proprio[:, None].expand(-1, frames.shape[1], -1), features]
        if self.kinematics is not None:  # the robot taken to be where the reference state is
            b, k = frames.shape[:2]
            robot = state[:, None].expand(b, k, -1).reshape(b * k, -1)
            anchor = state_anchor_error(robot, frames.reshape(b * k, -1), self.anchor_mode, self.kinematics)
            parts.append(anchor.reshape(b, k, -1).to(features.dtype))
        observation = torch.cat(parts, dim=-1)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            return self.student(TensorDict({self.student_key: observation}, batch_size=observation.shape[:-1]))[
                "action"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self.tensor_keys
        z, state, motion = tensordict.get(k.z_vl), tensordict.get(k.state), tensordict.get(k.motion)
        previous = tensordict.get(k.previous) if self.flow.config.context_frames else None
        proprio = tensordict.get(k.proprio)
        mask = tensordict.get(k.motion_mask, None)
        mask = torch.ones(motion.shape[:-1], dtype=torch.bool, device=motion.device) if mask is None else mask
        mask = mask[:, : self.frames]
        generated = self.flow.sample(z, state, previous, steps=self.sample_steps)[:, : self.frames]
        with torch.no_grad():
            target = self._actions(proprio, state, motion[:, : self.frames])
        error = self._actions(proprio, state, generated) - target
        tracking = masked_mean_square(error, mask)
        flow = self.flow_loss(tensordict)["loss_flow"]
        return TensorDict({"loss_flow": self.flow_weight * flow, "loss_tracking": self.tracking_weight * tracking,
                           "action_rmse": tracking.detach().sqrt()})
