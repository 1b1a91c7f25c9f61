"""Train and judge a :class:`~physiflow.modules.pointer.GoalPointer` on pointer views
(:mod:`physiflow.data.pointer_views`).

The loss is the squared image-plane error of the pointed position on the views where the object is visible, plus
the binary cross-entropy of the visibility logit on every view. The judgement (:func:`evaluate_goal_pointer`) is
in the room, not only in the image: the object's place that :meth:`GoalPointer.locate` derives from the pointed
position and the robot's pose, against the true one, by task and by range.
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torchrl.record.loggers import Logger
from tqdm import tqdm

from physiflow.data.pointer_views import PointerViews
from physiflow.modules.pointer import GoalPointer, GoalPointerConfig
from physiflow.modules.tokenizer import WordTokenizer
from physiflow.motion.tasks import TASKS
from physiflow.robot.conventions import quat_to_rot6d
from physiflow.trainers import optimisation_step


@dataclass(frozen=True)
class PointerTrainingConfig:
    """Optimisation of :func:`train_goal_pointer`."""

    steps: int = 6000
    batch_size: int = 64
    lr: float = 2e-3
    weight_decay: float = 1e-4
    visibility_weight: float = 0.1
    seed: int = 0
    log_every: int = 100

    def __post_init__(self):
        if self.steps < 1 or self.batch_size < 1 or self.lr <= 0:
            raise ValueError(f"PointerTrainingConfig: steps and batch_size must be >= 1 and lr > 0, got {self}")


def view_tokens(views: PointerViews) -> torch.Tensor:
    """``[N, L]`` the word-tokenizer ids of each view's instruction."""
    return WordTokenizer()(views.instructions)["input_ids"]


def view_states(views: PointerViews) -> torch.Tensor:
    """``[N, 38]`` the robot's state at each view (from its ``qpos``)."""
    q = views.data["qpos"]
    return torch.cat([q[:, :3], quat_to_rot6d(q[:, 3:7]), q[:, 7:]], dim=-1)


def pointer_loss(pointer: GoalPointer, ego: torch.Tensor, tokens: torch.Tensor, uv: torch.Tensor,
                 visible: torch.Tensor, *, visibility_weight: float) -> dict[str, torch.Tensor]:
    """``loss_pointer`` (squared image-plane error on the visible views) and ``loss_visible`` (weighted BCE)."""
    out = pointer(ego, tokens)
    error = (out["uv"] - uv).square().sum(-1)
    seen = visible.to(error.dtype)
    loss = (error * seen).sum() / seen.sum().clamp_min(1.0)
    bce = F.binary_cross_entropy_with_logits(out["visible_logit"], seen)
    return {"loss_pointer": loss, "loss_visible": visibility_weight * bce}


def train_goal_pointer(views: PointerViews, *, config: PointerTrainingConfig | None = None,
                       pointer_config: GoalPointerConfig | None = None, device: str | torch.device = "cpu",
                       logger: Logger | None = None, progress: bool = True) -> GoalPointer:
    """A :class:`GoalPointer` trained on ``views`` (the camera settings come from the views' config)."""
    config = config or PointerTrainingConfig()
    if len(views) < config.batch_size:
        raise ValueError(f"views: {len(views)} views, fewer than one batch of {config.batch_size}")
    vc = views.config
    pointer_config = pointer_config or GoalPointerConfig()
    pointer_config = dataclasses.replace(pointer_config, image_size=vc.image_size, ego_pitch_deg=vc.ego_pitch_deg,
                                         ego_fovy_deg=vc.ego_fovy_deg)
    torch.manual_seed(config.seed)
    pointer = GoalPointer(pointer_config).to(device).train()
    optimiser = torch.optim.AdamW(pointer.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, max_lr=config.lr, total_steps=config.steps,
                                                   pct_start=0.1)
    tokens, data = view_tokens(views), views.data
    generator = torch.Generator().manual_seed(config.seed)
    for step in tqdm(range(config.steps), desc="goal pointer", unit="step", disable=not progress):
        rows = torch.randint(len(views), (config.batch_size,), generator=generator)
        losses = pointer_loss(pointer, data["ego"][rows].to(device), tokens[rows].to(device),
                              data["uv"][rows].to(device), data["visible"][rows].to(device),
                              visibility_weight=config.visibility_weight)
        optimisation_step(sum(losses.values()), optimiser)
        schedule.step()
        if logger is not None and step % config.log_every == 0:
            for name, value in losses.items():
                logger.log_scalar(name, float(value.detach()), step=step)
    return pointer.eval()


RANGE_BINS_M = (0.0, 1.5, 3.0, 8.0)
""":func:`evaluate_goal_pointer` reports the place error by the object's range in these bins (m)."""


@torch.no_grad()
def evaluate_goal_pointer(pointer: GoalPointer, views: PointerViews, *, batch_size: int = 256) -> dict:
    """On ``views``: the image-plane error (in the [-1, 1] units of the image) and the place error (m, of
    :meth:`GoalPointer.locate` against the true place) on the visible views, by task and range, and the
    visibility's accuracy on all views."""
    device = next(pointer.parameters()).device
    tokens, states, data = view_tokens(views), view_states(views), views.data
    uv, logits = [], []
    for rows in torch.arange(len(views)).split(batch_size):
        out = pointer(data["ego"][rows].to(device), tokens[rows].to(device))
        uv.append(out["uv"].cpu())
        logits.append(out["visible_logit"].cpu())
    uv, logits, visible, task = torch.cat(uv), torch.cat(logits), data["visible"], data["task_id"]
    place = pointer.locate(uv[visible], states[visible], task[visible])
    place_error = (place - data["goal"][visible]).norm(dim=-1)
    image_error = (uv[visible] - data["uv"][visible]).norm(dim=-1)
    distance = data["goal"][visible].norm(dim=-1)

    def figures(error: torch.Tensor) -> dict:
        if len(error) == 0:
            return {"n": 0}
        return {"n": len(error), "median": float(error.median()), "mean": float(error.mean()),
                "p90": float(error.quantile(0.9))}

    seen_task = task[visible]
    return {
        "views": len(views), "visible": int(visible.sum()),
        "visibility_accuracy": float(((logits > 0) == visible).float().mean()),
        "image_error": figures(image_error), "place_error_m": figures(place_error),
        "place_error_m_by_task": {TASKS[int(t)]: figures(place_error[seen_task == t]) for t in seen_task.unique()},
        "place_error_m_by_range": {f"{lo}-{hi}": figures(place_error[(distance >= lo) & (distance < hi)])
                                   for lo, hi in itertools.pairwise(RANGE_BINS_M)},
    }
