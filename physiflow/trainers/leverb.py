"""DAgger for the LeVERB-style baseline in the VLA scenes, through a torchrl ``Collector``.

The expert is the deployable tracker following the scene's ground-truth motion (a
:class:`~physiflow.modules.hierarchy.HierarchicalPolicy` with a ``ReferencePlanner`` and a
``TrackerController``): the tracker teacher's privileged observation exists only in the tracking task, and
the student is its DAgger-distilled deployable copy. The learner sees only ``z_vl`` (the same intent
module) and proprioception. Each iteration collects with a per-step mixture (expert with probability
``beta``, decaying to 0), labels every visited state with the expert's action, aggregates, and refits.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import Collector
from tqdm import tqdm

from physiflow.losses.common import total_loss
from physiflow.losses.leverb import LatentVerbBCLoss
from physiflow.modules.hierarchy import HierarchicalPolicy
from physiflow.modules.leverb import LatentVerbPolicy
from physiflow.trainers import optimisation_step


class DAggerMixture(TensorDictModuleBase):
    """Runs the expert (into ``expert_action``) and the learner; acts with the expert with probability ``beta``."""

    def __init__(self, expert: HierarchicalPolicy, learner: HierarchicalPolicy, *, beta: float = 1.0, seed: int = 0):
        super().__init__()
        if expert.action_key != "expert_action" or learner.action_key != "action":
            raise ValueError("the expert must write 'expert_action' and the learner 'action'")
        if expert.config.state_root == learner.config.state_root:
            raise ValueError("expert and learner need different HierarchyConfig.state_root")
        self.expert, self.learner, self.beta = expert, learner, beta
        self.generator = torch.Generator().manual_seed(seed)
        self.in_keys = list(dict.fromkeys(expert.in_keys + learner.in_keys))
        self.out_keys = list(dict.fromkeys(learner.out_keys + expert.out_keys))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        self.expert(tensordict)
        self.learner(tensordict)
        expert, learner = tensordict.get("expert_action"), tensordict.get("action")
        use_expert = torch.rand(expert.shape[:-1], generator=self.generator) < self.beta
        tensordict.set("action", torch.where(use_expert[..., None].to(expert.device), expert, learner))
        return tensordict


def _labelled(batch: TensorDictBase, learner: HierarchicalPolicy) -> TensorDict:
    flat = batch.reshape(-1)
    z = flat.get(("next", learner.config.state_root, "z_vl"))
    proprio = flat.get(("observation", "proprio"))
    return TensorDict({"input": torch.cat([z, proprio], dim=-1), "target": flat.get("expert_action")},
                      batch_size=[flat.shape[0]])


def fit_latent_verb(net: LatentVerbPolicy, data: TensorDict, *, steps: int, batch_size: int = 256,
                    lr: float = 1e-3, seed: int = 0) -> float:
    """Regress the expert's actions on ``data`` (keys ``input``, ``target``) with :class:`LatentVerbBCLoss`;
    returns the last minibatch MSE."""
    loss_module = LatentVerbBCLoss(net)
    optimizer = torch.optim.Adam(net.net.parameters(), lr=lr)
    generator = torch.Generator().manual_seed(seed)
    loss = torch.zeros(())
    for _ in range(steps):
        loss = total_loss(loss_module(data[torch.randint(0, data.shape[0], (batch_size,), generator=generator)]))
        optimisation_step(loss, optimizer)
    return float(loss.detach())


def train_latent_verb_dagger(env, expert: HierarchicalPolicy, learner: HierarchicalPolicy, net: LatentVerbPolicy,
                             *, iterations: int = 4, frames_per_iteration: int = 1000, fit_steps: int = 300,
                             seed: int = 0, progress: bool = True) -> list[dict]:
    """DAgger on ``env`` (a scene env wrapped by ``hierarchical_env(env, expert, learner)``); returns one
    record per iteration (``beta``, ``frames``, ``mse``, ``expert_agreement``: RMS action gap on the batch)."""
    mixture = DAggerMixture(expert, learner, seed=seed)
    collector = Collector(env, mixture, frames_per_batch=frames_per_iteration,
                          total_frames=frames_per_iteration * iterations)
    dataset, history = None, []
    for it, batch in enumerate(tqdm(collector, total=iterations, desc="LeVERB DAgger", disable=not progress)):
        labelled = _labelled(batch, learner)
        net.update_normalizer(labelled["input"])  # statistics from each new batch once
        if dataset is None:
            net.action_offset.copy_(labelled["target"].mean(0))
        dataset = labelled if dataset is None else torch.cat([dataset, labelled])
        gap = float((batch["action"] - batch["expert_action"]).square().mean().sqrt())
        mse = fit_latent_verb(net, dataset, steps=fit_steps, seed=seed + it)
        history.append({"iteration": it, "beta": mixture.beta, "frames": int(dataset.shape[0]), "mse": mse,
                        "action_gap_rms": gap})
        mixture.beta = max(0.0, 1.0 - (it + 1) / max(iterations - 1, 1))
        collector.update_policy_weights_()
    collector.shutdown()
    return history
