"""Deployment: the inference path (CVAE prior, flow model with its sampler, student tracker) as TorchScript.

Each brain is traced (``torch.jit.trace``) with its observation normalisation inside, so a deployment
runtime needs only the three ``.pt`` files and libtorch:

* ``intent_prior.pt`` — ``(ego [B, 3, S, S], exo, input_ids [B, L], attention_mask [B, L]) -> z_vl [B, D]``
  (images already in [-1, 1], see :func:`~physiflow.modules.intent.preprocess_images`);
* ``flow_sampler.pt`` — ``(z_vl [B, D], state_heading [B, 38], noise [B, H, 38]) -> chunk [B, H, 38]``
  (the Euler sampler unrolled over the configured steps; the noise is an input so runs are reproducible);
* ``tracker.pt`` — ``(student observation [B, S]) -> residual action [B, 29]`` (the mean action; S = 515 with
  the anchor error, see ``physiflow.envs.tracking.student_layout``).

:func:`export_inference_path` writes them and checks each traced graph against the eager module.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import torch
from torch import nn

from physiflow.modules.chunking import ODOMETRY_DIM
from physiflow.modules.system import PhysiFlowSystem


class FlowSampler(nn.Module):
    """The flow model's sampler with the noise as an input: ``(z, state, noise) -> chunk`` (the 50 Hz chunk,
    :meth:`~physiflow.modules.flow.MotionFlowMatcher.chunk` of the sampled tokens)."""

    def __init__(self, flow: nn.Module, *, steps: int | None = None):
        super().__init__()
        self.flow, self.steps = flow, steps or flow.config.sample_steps

    def forward(self, z: torch.Tensor, state: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        return self.flow.chunk(self.flow.sample(z, state, steps=self.steps, noise=noise), state)


class MeanAction(nn.Module):
    """A Gaussian policy head's mean action, tensor in and tensor out (the traceable form of the
    deterministic student actor)."""

    def __init__(self, head: nn.Module):
        super().__init__()
        self.head = head

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.head(obs)[0]


class PriorPath(nn.Module):
    """The CVAE's 10 Hz prior path on preprocessed images and tokens (and the odometry ``[B, 4]`` for a model
    that reads it)."""

    def __init__(self, intent: nn.Module):
        super().__init__()
        self.intent = intent

    def forward(self, ego, exo, input_ids, attention_mask, *odometry) -> torch.Tensor:
        return self.intent.infer(ego, exo, input_ids, attention_mask, *odometry)


def example_inputs(system: PhysiFlowSystem, *, batch: int = 1, seed: int = 0) -> dict[str, tuple[torch.Tensor, ...]]:
    """Random inputs of the right shapes for each exported graph."""
    g = torch.Generator().manual_seed(seed)
    size, latent = system.image_size, system.intent.config.latent_dim
    tokens = system.tokenizer(["walk to the chair and sit down"] * batch)
    images = tuple(2 * torch.rand(batch, 3, size, size, generator=g) - 1 for _ in range(2))
    horizon = system.flow.config.horizon
    obs_dim = system.tracker.student_head.norm.mean.shape[0]
    odometry = (torch.randn(batch, ODOMETRY_DIM, generator=g),) if system.intent.config.odometry else ()
    return {
        "intent_prior": (*images, tokens["input_ids"], tokens["attention_mask"], *odometry),
        "flow_sampler": (torch.randn(batch, latent, generator=g), 0.1 * torch.randn(batch, 38, generator=g),
                         torch.randn(batch, horizon, 38, generator=g)),
        "tracker": (torch.randn(batch, obs_dim, generator=g),),
    }


def export_inference_path(system: PhysiFlowSystem, out: str | Path, *, atol: float = 1e-4) -> dict[str, float]:
    """Trace the three graphs into ``out``; returns each graph's max |traced - eager| on fresh inputs
    (a ``RuntimeError`` when one exceeds ``atol``)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    modules = {"intent_prior": PriorPath(system.intent), "flow_sampler": FlowSampler(system.flow),
               "tracker": MeanAction(system.tracker.student_head)}
    trace_inputs, check_inputs = example_inputs(system, seed=0), example_inputs(system, batch=2, seed=1)
    errors = {}
    for name, module in modules.items():
        module.eval()
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            traced = torch.jit.trace(module, trace_inputs[name], check_trace=False)
            path = out / f"{name}.pt"
            traced.save(str(path))
            loaded = torch.jit.load(str(path))
            errors[name] = float((loaded(*check_inputs[name]) - module(*check_inputs[name])).abs().max())
        if errors[name] > atol:
            raise RuntimeError(f"exported {name} differs from the eager module by {errors[name]:.2e} > {atol}")
    return errors
