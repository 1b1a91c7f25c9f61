"""Stages 3 and 4: train a motion generator (flow matching or a baseline) on motion-chunk data."""

from __future__ import annotations

import time

import torch
import torch.distributed as dist
from tensordict import TensorDictBase
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torchrl.record.loggers import Logger
from tqdm import tqdm

from physiflow.losses.common import total_loss
from physiflow.trainers import optimisation_step


class TotalLoss(nn.Module):
    """``loss_module(td)``'s ``loss_*`` entries summed (a tensor output, what ``DistributedDataParallel`` wraps);
    the last output is kept in :attr:`last` for logging."""

    def __init__(self, loss_module: nn.Module):
        super().__init__()
        self.loss_module = loss_module
        self.last: TensorDictBase | None = None

    def forward(self, td: TensorDictBase) -> torch.Tensor:
        self.last = self.loss_module(td)
        return total_loss(self.last)


def train_generator(loss_module, data: TensorDictBase, *, steps: int, batch_size: int = 64, lr: float = 3e-4,
                    seed: int = 0, logger: Logger | None = None, parameters=None, progress: bool = True,
                    desc: str = "generator", weight_decay: float = 1e-4, max_grad_norm: float = 1.0) -> list[float]:
    """AdamW (cosine learning-rate decay, gradient norm clipped at ``max_grad_norm``) on the sum of ``loss_*``
    entries over random minibatches of ``data``; returns the loss curve.

    ``parameters`` defaults to the loss module's trainable parameters (a frozen tracker inside a
    stage-4 loss has ``requires_grad=False`` and is skipped). Inside an initialised ``torch.distributed``
    process group (e.g. under ``torchrun``) the loss is wrapped in ``DistributedDataParallel``: each rank
    draws its own minibatches (seed + rank), gradients are averaged by DDP, and only rank 0 logs.
    """
    total_loss = TotalLoss(loss_module)
    distributed = dist.is_available() and dist.is_initialized()
    rank = dist.get_rank() if distributed else 0
    model = DistributedDataParallel(total_loss) if distributed else total_loss
    generator = torch.Generator().manual_seed(seed + rank)
    logger = logger if rank == 0 else None
    progress = progress and rank == 0
    params = [p for p in (parameters or loss_module.parameters()) if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay)
    scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=max(steps, 1))
    curve = []
    start = time.perf_counter()
    for step in tqdm(range(steps), desc=desc, disable=not progress):
        idx = torch.randint(0, data.shape[0], (batch_size,), generator=generator)
        total = model(data[idx])
        out = total_loss.last
        optimisation_step(total, optimizer, clip_parameters=params, max_grad_norm=max_grad_norm)
        scheduler.step()
        curve.append(float(total.detach()))
        if logger is not None and step % 20 == 0:
            for key, value in out.items():
                if value.numel() == 1:
                    logger.log_scalar(f"{desc}/{key}", float(value.detach()), step=step)
            logger.log_scalar(f"{desc}/steps_per_s", (step + 1) / (time.perf_counter() - start), step=step)
    return curve
