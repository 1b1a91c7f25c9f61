"""The nine metrics of the paper's Table I for the intent CVAE (definitions in each docstring line).

The paper names the metrics without defining all of them; these are our definitions, computed on a
held-out batch (motion increments ``m``; errors are MSE over horizon and features):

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
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def _mse(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).square().mean())


def _prior_means(model, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    feature, _ = model.encode(batch["ego"], batch["exo"], batch["input_ids"], batch["attention_mask"])
    return model.prior(feature)[0]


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


@torch.no_grad()
def intent_metrics(model, batch: dict[str, torch.Tensor], gallery: dict[str, torch.Tensor] | None = None
                   ) -> dict[str, float]:
    """Table I metrics on ``batch`` (keys: ego, exo, input_ids, attention_mask, motion, task_id, episode);
    retrieval searches ``gallery`` (same keys, default: the batch itself)."""
    model.eval()
    ego, exo, ids, mask, m = batch["ego"], batch["exo"], batch["input_ids"], batch["attention_mask"], batch["motion"]
    task, episode = batch["task_id"], batch["episode"]
    feature, text = model.encode(ego, exo, ids, mask)
    mu_prior, sigma_prior = model.prior(feature)
    mu_post, sigma_post = model.posterior(feature, m, mu_prior)
    recon_post = _mse(model.decode(mu_post, text), m)
    recon_prior = _mse(model.decode(mu_prior, text), m)
    shuffled, _ = model.posterior(feature, m.roll(1, dims=0), mu_prior)
    kl = 0.5 * (torch.log(sigma_prior**2 / sigma_post**2) + (sigma_post**2 + (mu_post - mu_prior) ** 2)
                / sigma_prior**2 - 1).sum(-1).mean()
    gallery = batch if gallery is None else gallery
    g_latent = mu_prior if gallery is batch else _prior_means(model, gallery)
    cross, same_task = _retrieval(mu_prior, task, episode, g_latent, gallery["task_id"], gallery["episode"])
    text_latent = model.text_latent(text)
    text_hits = (F.normalize(text_latent, dim=-1) @ F.normalize(mu_prior, dim=-1).T).argmax(dim=1)
    return {
        "recon_post": recon_post, "recon_prior": recon_prior,
        "future_shuffle_gap": _mse(model.decode(shuffled, text), m) - recon_post, "kl": float(kl),
        "retrieval_cross_episode": cross, "retrieval_same_task": same_task,
        "retrieval_top1": float((task[text_hits] == task).float().mean()),
        "text_use_gap_zero": _mse(model.decode(mu_prior, torch.zeros_like(text)), m) - recon_prior,
        "z_use_gap": _mse(model.decode(torch.zeros_like(mu_post), text), m) - recon_post,
    }  # fmt: skip
