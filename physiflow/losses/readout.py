"""The task readout's loss: the intent's latent to the task oracle's features (:mod:`physiflow.modules.readout`)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from torchrl.objectives import LossModule

from physiflow.losses.common import masked_mean_square
from physiflow.motion.tasks import NUM_TASKS, ORACLE_FACING, ORACLE_GOAL, ORACLE_SIDE


def _masked_mse(error: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``error**2 [B, F]`` over the rows where ``mask [B]`` holds (0 when none does)."""
    return masked_mean_square(error[:, None], mask[:, None])


class TaskReadoutLoss(LossModule):
    """``loss_task`` (cross-entropy of the task), ``loss_goal``, ``loss_side`` and ``loss_facing`` (squared errors,
    each on the samples whose task has that feature), with the detached metrics ``task_accuracy`` and
    ``goal_error_m`` (mean distance of the goal estimate on the samples with a goal).

    Keys (``set_keys``): ``z_vl`` ``[B, D]`` (the intent's prior means) and ``oracle`` ``[B, ORACLE_DIM]`` (the
    :func:`~physiflow.motion.tasks.task_oracle` features in the readout's ``goal_frame``: of each sample, or of its
    episode's start; the task's one-hot first: what the readout estimates, :mod:`physiflow.modules.readout`).
    """

    @dataclass
    class _AcceptedKeys:
        """Input keys: the intent's latents and their oracle features."""

        z_vl: str = "z_vl"
        oracle: str = "oracle"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ("loss_task", "loss_goal", "loss_side", "loss_facing", "task_accuracy", "goal_error_m")

    def __init__(self, readout):
        super().__init__()
        self.readout = readout

    @property
    def in_keys(self) -> list:
        return [self.tensor_keys.z_vl, self.tensor_keys.oracle]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self.tensor_keys
        oracle = tensordict.get(k.oracle)
        out = self.readout(tensordict.get(k.z_vl))
        task = oracle[:, :NUM_TASKS].argmax(dim=-1)
        has = {name: getattr(self.readout, f"{name}_mask")[task] > 0 for name in ("goal", "side", "facing")}
        goal_error = out["goal"] - oracle[:, ORACLE_GOAL]
        with torch.no_grad():
            accuracy = (out["task_logits"].argmax(dim=-1) == task).float().mean()
            distance = goal_error.norm(dim=-1)
            goal_m = (distance * has["goal"]).sum() / has["goal"].sum().clamp_min(1)
        return TensorDict({
            "loss_task": F.cross_entropy(out["task_logits"], task),
            "loss_goal": _masked_mse(goal_error, has["goal"]),
            "loss_side": _masked_mse((out["side"] - oracle[:, ORACLE_SIDE])[:, None], has["side"]),
            "loss_facing": _masked_mse(out["facing"] - oracle[:, ORACLE_FACING], has["facing"]),
            "task_accuracy": accuracy, "goal_error_m": goal_m,
        })  # fmt: skip
