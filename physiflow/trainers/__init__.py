"""Training loops of the four stages, and the optimisation step they share."""

from __future__ import annotations

from collections.abc import Iterable

import torch


def optimisation_step(total: torch.Tensor, optimizer: torch.optim.Optimizer, *,
                      clip_parameters: Iterable[torch.nn.Parameter] | None = None,
                      max_grad_norm: float | None = None) -> None:
    """``total.backward()`` and one ``optimizer`` step, clipping the gradient norm of ``clip_parameters`` to
    ``max_grad_norm`` first when both are given."""
    optimizer.zero_grad()
    total.backward()
    if max_grad_norm is not None:
        if clip_parameters is None:
            raise ValueError("max_grad_norm needs clip_parameters")
        torch.nn.utils.clip_grad_norm_(clip_parameters, max_grad_norm)
    optimizer.step()
