"""The nine metrics of the paper's Table I for the intent CVAE (definitions in each docstring line).

The paper names the metrics without defining all of them; these are our definitions, computed on a
held-out batch (motion increments ``m``, standardised by the model's fitted statistics so that every
feature weighs the same; errors are MSE over horizon and features):

* ``recon_post`` — error of the decoder at the posterior mean ``mu_post`` (what training reconstructs).
* ``recon_prior`` — error of the decoder at the prior mean ``mu_rho`` (what inference can reconstruct).
* ``future_shuffle_gap`` — ``recon_post`` with every sample's future motion in the posterior replaced by
  another sample's, minus ``recon_post``: how much the posterior reads the future.
* ``kl`` — mean ``KL(q || p)`` over the batch (nats, summed over latent dimensions).
* ``retrieval_cross_episode`` — share of samples whose nearest ``mu_rho`` (cosine) among samples of *other
  episodes* (the ``gallery``, e.g. the training episodes; by default the batch's other episodes) has the
  same task.
* ``retrieval_same_task`` — share of samples whose nearest task centroid of ``mu_rho`` (centroids from the
  other episodes' samples) is their own task.
* ``retrieval_top1`` — text-to-latent retrieval: share of instructions whose nearest ``mu_rho`` in the batch
  (cosine to the text embedding in latent space) belongs to a sample of the same task.
* ``text_use_gap_zero`` — prior reconstruction error with the decoder's text input zeroed, minus
  ``recon_prior``: how much the decoder uses the text.
* ``z_use_gap`` — error with ``z = 0`` minus ``recon_post``: how much the decoder uses the latent.

and, beyond the paper:

* ``goal_probe_r2`` — a ridge regression from the prior mean ``mu_rho`` to the task's goal point in the
  robot's heading frame (:func:`~physiflow.motion.tasks.task_goal`), fitted on the ``gallery`` (the training
  episodes) and scored on the batch: ``1 - SSE / SST`` pooled over both coordinates, on the samples with
  images and a goal. How well the prior says where to go from the two views and the instruction.
* ``progress_probe_r2`` — how much of the task is left: the same ridge probe from ``mu_rho`` to the remaining
  distance (on the tasks whose progress is a distance) and, separately, to the remaining turn (the turns), from
  the goal in the heading frame (:func:`~physiflow.motion.tasks.remaining`); the mean of the two R^2
  (``progress_probe_r2[distance]``, ``progress_probe_r2[turn]``).
* ``pointer_error`` — for the keypoint vision tower, the mean image-plane distance (image coordinates in
  [-1, 1]) of the ego view's first keypoint to the named object, on the samples where it is in view: how well
  the tower finds the object (what the ``pointer`` loss term trains).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase

from physiflow.losses.common import gaussian_kl
from physiflow.losses.intent import CVAECurriculumLoss
from physiflow.motion.tasks import PROGRESS_KINDS, TASK_SPECS, TASKS, remaining
from physiflow.trainers.intent import encode_samples, prior_latents

PROBE_RIDGE = 1.0  # ridge penalty of the goal probe (on latents centred by the training mean)


def _per_sample_mse(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a - b).square().flatten(1).mean(1)


def _sample_terms(model, part: TensorDictBase) -> dict[str, torch.Tensor]:
    """Per-sample errors and latents of one chunk (``shuffled``: the future of the chunk's previous sample)."""
    keys = CVAECurriculumLoss.default_keys()
    feature, text, keypoints = encode_samples(model, part, keypoints=True)
    target = model.standardize(part[keys.motion])
    mu_prior, sigma_prior = model.prior(feature)
    mu_post, sigma_post = model.posterior(feature, target, mu_prior)
    shuffled, _ = model.posterior(feature, target.roll(1, dims=0), mu_prior)
    return {
        "recon_post": _per_sample_mse(model.decode(mu_post, text), target),
        "recon_prior": _per_sample_mse(model.decode(mu_prior, text), target),
        "shuffled": _per_sample_mse(model.decode(shuffled, text), target),
        "text_zero": _per_sample_mse(model.decode(mu_prior, torch.zeros_like(text)), target),
        "z_zero": _per_sample_mse(model.decode(torch.zeros_like(mu_post), text), target),
        "kl": gaussian_kl(mu_post, sigma_post, mu_prior, sigma_prior).sum(-1),
        "mu_prior": mu_prior, "text_latent": model.text_latent(text),
        **_pointer_error(part, keypoints),
    }


def _pointer_error(part: TensorDictBase, keypoints: torch.Tensor | None) -> dict[str, torch.Tensor]:
    """``{"pointer_error" [B]}``: image-plane distance of the ego view's first keypoint to the named object,
    NaN where the object is not in view (nothing without keypoints or goal pixels)."""
    keys = CVAECurriculumLoss.default_keys()
    if keypoints is None or keys.goal_pixel not in part.keys():
        return {}
    error = (keypoints[:, 0] - part[keys.goal_pixel]).norm(dim=-1)
    return {"pointer_error": torch.where(part[keys.goal_pixel_valid], error, torch.nan)}


def _retrieval(query: torch.Tensor, q_task, q_episode, gallery: torch.Tensor, g_task, g_episode) -> tuple[float, float]:
    """(nearest-neighbour task accuracy, nearest-centroid task accuracy), other episodes only."""
    q, g = F.normalize(query, dim=-1), F.normalize(gallery, dim=-1)
    sim = q @ g.T
    sim[q_episode[:, None] == g_episode[None, :]] = -torch.inf
    nearest = (g_task[sim.argmax(dim=1)] == q_task).float().mean()
    hits = []
    for i in range(len(q_task)):
        others = g_episode != q_episode[i]
        tasks = g_task[others].unique()
        cents = F.normalize(torch.stack([g[others & (g_task == t)].mean(0) for t in tasks]), dim=-1)
        hits.append(bool(tasks[(cents @ q[i]).argmax()] == q_task[i]))
    return float(nearest), sum(hits) / len(hits)


def _goal_rows(batch: TensorDictBase) -> torch.Tensor:
    k, ones = CVAECurriculumLoss.default_keys(), torch.ones(batch.shape[0], dtype=torch.bool)
    return batch.get(k.goal_valid, ones) & batch.get(k.has_images, ones)


def goal_probe_r2(train_z: torch.Tensor, train_goal: torch.Tensor, test_z: torch.Tensor, test_goal: torch.Tensor,
                  *, ridge: float = PROBE_RIDGE) -> float:
    """R^2 on ``test`` of a ridge regression ``z [N, D] -> goal [N, G]`` fitted on ``train`` (pooled over G)."""
    if len(train_z) < 2 or len(test_z) < 2:
        raise ValueError(f"goal probe: need at least 2 training and 2 test samples, got {len(train_z)} and "
                         f"{len(test_z)}")
    z_mean, g_mean = train_z.mean(0), train_goal.mean(0)
    x, y = (train_z - z_mean).double(), (train_goal - g_mean).double()
    weights = torch.linalg.solve(x.T @ x + ridge * torch.eye(x.shape[1], dtype=x.dtype), x.T @ y)
    predicted = (test_z - z_mean).double() @ weights + g_mean.double()
    sse = (predicted - test_goal.double()).square().sum()
    sst = (test_goal.double() - test_goal.double().mean(0)).square().sum()
    return float(1.0 - sse / sst)


def _progress_rows(samples: TensorDictBase, kind: str) -> torch.Tensor:
    tasks = torch.tensor([i for i, name in enumerate(TASKS) if TASK_SPECS[name].progress == kind])
    return _goal_rows(samples) & torch.isin(samples["task_id"], tasks)


def _progress_probe(train_z, gallery: TensorDictBase, test_z, batch: TensorDictBase) -> dict[str, float]:
    """``progress_probe_r2`` and its parts (see the module docstring)."""
    goal, out = CVAECurriculumLoss.default_keys().goal, {}
    for kind in (k for k in PROGRESS_KINDS if k is not None):
        fit, test = _progress_rows(gallery, kind), _progress_rows(batch, kind)
        if fit.sum() < 2 or test.sum() < 2:
            continue
        target = [torch.as_tensor(remaining(kind, s[goal][rows].numpy()))[:, None] for s, rows in ((gallery, fit),
                                                                                                  (batch, test))]
        out[f"progress_probe_r2[{kind}]"] = goal_probe_r2(train_z[fit], target[0], test_z[test], target[1])
    if out:
        out["progress_probe_r2"] = sum(out.values()) / len(out)
    return out


@torch.no_grad()
def intent_metrics(model, batch: TensorDictBase, gallery: TensorDictBase | None = None, *,
                   chunk: int = 256, probe_per_task: bool = False) -> dict[str, float]:
    """Table I metrics and the goal probe on ``batch`` (a TensorDict under :class:`CVAECurriculumLoss`'s default
    keys, as :func:`~physiflow.trainers.intent.prepare_samples` writes it, plus ``"episode"``; the goal keys are
    optional); retrieval searches and the goal probe is fitted on ``gallery`` (same keys, default: the batch
    itself). Evaluated in chunks of ``chunk`` samples.
    ``probe_per_task`` adds ``goal_probe_r2[<task>]``: the same probe scored on each task's samples alone."""
    model.eval()
    parts = [_sample_terms(model, part) for part in batch.split(chunk)]
    terms = {k: torch.cat([p[k] for p in parts]) for k in parts[0]}
    mean = {k: float(v.mean()) for k, v in terms.items() if v.dim() == 1}
    task, episode, mu_prior = batch["task_id"], batch["episode"], terms["mu_prior"]
    gallery = batch if gallery is None else gallery
    g_latent = mu_prior if gallery is batch else prior_latents(model, gallery, batch_size=chunk)
    cross, same_task = _retrieval(mu_prior, task, episode, g_latent, gallery["task_id"], gallery["episode"])
    text_hits = (F.normalize(terms["text_latent"], dim=-1) @ F.normalize(mu_prior, dim=-1).T).argmax(dim=1)
    metrics = {
        "recon_post": mean["recon_post"], "recon_prior": mean["recon_prior"],
        "future_shuffle_gap": mean["shuffled"] - mean["recon_post"], "kl": mean["kl"],
        "retrieval_cross_episode": cross, "retrieval_same_task": same_task,
        "retrieval_top1": float((task[text_hits] == task).float().mean()),
        "text_use_gap_zero": mean["text_zero"] - mean["recon_prior"],
        "z_use_gap": mean["z_zero"] - mean["recon_post"],
    }  # fmt: skip
    if "pointer_error" in terms and terms["pointer_error"].isfinite().any():
        metrics["pointer_error"] = float(terms["pointer_error"].nanmean())
    goal = CVAECurriculumLoss.default_keys().goal
    if goal in batch.keys() and goal in gallery.keys():
        train_rows, test_rows = _goal_rows(gallery), _goal_rows(batch)
        fit = (g_latent[train_rows], gallery[goal][train_rows])
        metrics["goal_probe_r2"] = goal_probe_r2(*fit, mu_prior[test_rows], batch[goal][test_rows])
        metrics.update(_progress_probe(g_latent, gallery, mu_prior, batch))
        for index, name in enumerate(TASKS if probe_per_task else ()):
            rows = test_rows & (task == index)
            if rows.sum() >= 2:
                metrics[f"goal_probe_r2[{name}]"] = goal_probe_r2(*fit, mu_prior[rows], batch[goal][rows])
    return metrics
