"""``CVAECurriculumLoss``: the intent CVAE's losses with the paper's two-phase curriculum.

``L = L_recon + beta KL(post || prior) + L_PC + L_VL + L_aux + lambda_disc L_disc + lambda_goal L_goal`` where

* ``L_recon`` — time-weighted MSE of the reconstructed motion increments, standardised by the model's fitted
  statistics (``w_t = decay^(t-1)``, normalised);
* ``KL`` — ``KL(N(mu_post, sigma_post^2) || N(mu_rho, sigma_rho^2))`` summed over latent dimensions, each
  dimension's batch mean floored at ``free_bits`` nats (free bits: a dimension below the floor costs nothing,
  so the posterior can carry the future without the KL pulling it back onto the prior);
* ``L_PC`` — prior/posterior consistency: decoder output from ``mu_rho`` vs from ``mu_post`` (posterior
  side detached, so the prior learns to imitate the posterior);
* ``L_VL`` — InfoNCE between ``mu_rho`` and the text embeddings of the batch (cosine / ``tau``);
* ``L_aux`` — instruction (task) classification from ``mu_rho`` + a z-use margin (decoding with z must beat
  decoding with z = 0 by ``zuse_margin``) + a ``sigma_rho`` regulariser (``mean(log(sigma_rho)^2)``);
* ``L_disc`` — the modality discriminator (vision-language vs language-only) behind gradient reversal;
* ``L_goal`` (ours, not the paper's; off unless ``goal > 0``) — goal regression from ``mu_rho``: squared error to
  the task's goal point in the robot's heading frame (metres), on the samples with images and a goal; 0 when
  the batch has no ``goal``. It is on from the first step, like the reconstruction.
* ``L_pointer`` (ours; off unless ``pointer > 0``; the keypoint vision tower only) — the ego view's first
  keypoint is pulled onto the named object's place in that image (``goal_pixel [B, 2]``, image coordinates in
  [-1, 1], where ``goal_pixel_valid``): squared error, on the samples with images where the object is in view.
  It teaches the tower where "the red box" is directly, instead of through the goal regression. On from the first
  step.

Phase 1 (``step < phase1_steps``) optimises recon + KL only; phase 2 warms PC, VL, aux and disc in linearly over
``warmup_steps``. Each Table I ablation is a switch: ``use_pc``, ``use_disc``, ``use_vl``, ``curriculum``
(``False``: every weight on from step 0 and uniform time weights); LoRA and the text scale are model switches.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from torchrl.objectives import LossModule

from physiflow.losses.common import gaussian_kl


@dataclass
class CurriculumWeights:
    """Weights, schedule and ablation switches of :class:`CVAECurriculumLoss`."""

    beta: float = 0.01
    free_bits: float = 0.0  # nats per latent dimension below which the KL costs nothing
    pc: float = 1.0
    vl: float = 0.1
    classification: float = 0.1
    zuse: float = 0.1
    sigma: float = 0.01
    disc: float = 0.1
    tau: float = 0.07
    goal: float = 0.0
    pointer: float = 0.0
    zuse_margin: float = 0.05
    time_decay: float = 0.9
    phase1_steps: int = 1000
    warmup_steps: int = 1000
    use_pc: bool = True
    use_vl: bool = True
    use_disc: bool = True
    curriculum: bool = True


class CVAECurriculumLoss(LossModule):
    """See the module docstring; call :meth:`step_schedule` once per optimisation step."""

    @dataclass
    class _AcceptedKeys:
        """Input keys (configurable with ``set_keys``)."""

        ego: str | tuple = ("pixels", "ego")
        exo: str | tuple = ("pixels", "exo")
        input_ids: str = "input_ids"
        attention_mask: str = "attention_mask"
        motion: str = "motion_increments"
        has_images: str = "has_images"
        odometry: str = "odometry"
        task_id: str = "task_id"
        goal: str = "goal"
        goal_valid: str = "goal_valid"
        goal_pixel: str = "goal_pixel"
        goal_pixel_valid: str = "goal_pixel_valid"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    TERMS = ("recon", "kl", "pc", "vl", "aux", "disc", "goal", "pointer")

    @property
    def in_keys(self) -> list:
        """Every accepted key (after ``set_keys``); the views, ``has_images``, ``odometry`` (read by a model with
        ``config.odometry`` only), the goal and the goal-pixel keys are optional."""
        return list(dataclasses.asdict(self.tensor_keys).values())

    @property
    def out_keys(self) -> list[str]:
        """``loss_<term>``, the detached ``raw_<term>`` and ``weight_<term>`` of each of :attr:`TERMS`, ``phase``."""
        return [f"{kind}_{term}" for kind in ("loss", "raw", "weight") for term in self.TERMS] + ["phase"]

    def __init__(self, model, weights: CurriculumWeights | None = None):
        super().__init__()
        self.model = model
        self.weights = weights or CurriculumWeights()
        if self.weights.pointer != 0 and model.config.vision_tower != "keypoints":
            raise ValueError(f"CurriculumWeights.pointer={self.weights.pointer}: the pointer term trains the keypoint "
                             f"vision tower, this model's is {model.config.vision_tower!r}")
        self.register_buffer("step", torch.zeros((), dtype=torch.long))

    def step_schedule(self) -> None:
        self.step += 1

    def phase_weights(self) -> dict[str, float]:
        """The current weight of each term (after phase, warm-up and ablation switches)."""
        w = self.weights
        if w.curriculum:
            step = int(self.step)
            ramp = 0.0 if step < w.phase1_steps else min(1.0, (step - w.phase1_steps + 1) / max(w.warmup_steps, 1))
        else:
            ramp = 1.0
        return {"recon": 1.0, "kl": w.beta, "pc": ramp * w.pc * w.use_pc, "vl": ramp * w.vl * w.use_vl,
                "aux": ramp, "disc": ramp * w.disc * w.use_disc, "goal": w.goal,
                "pointer": w.pointer}

    def time_weights(self, horizon: int, device) -> torch.Tensor:
        decay = self.weights.time_decay if self.weights.curriculum else 1.0
        weights = decay ** torch.arange(horizon, device=device, dtype=torch.float32)
        return weights / weights.sum()

    def _weighted_mse(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        per_step = (a - b).square().mean(dim=(0, 2))
        return (per_step * self.time_weights(a.shape[1], a.device)).sum()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k, w = self.tensor_keys, self.weights
        motion = tensordict.get(k.motion)
        has_images = tensordict.get(k.has_images, None)
        out = self.model(tensordict.get(k.ego, None), tensordict.get(k.exo, None), tensordict.get(k.input_ids),
                         tensordict.get(k.attention_mask), motion, has_images, tensordict.get(k.odometry, None))
        weights = self.phase_weights()
        recon = self._weighted_mse(out["recon"], out["target"])
        kl_dims = gaussian_kl(out["mu_post"], out["sigma_post"], out["mu_prior"], out["sigma_prior"]).mean(0)
        kl = kl_dims.sum()
        kl_cost = kl_dims.clamp_min(w.free_bits).sum()
        pc = self._weighted_mse(out["recon_prior"], out["recon_post_mean"].detach())
        logits = F.normalize(out["mu_prior"], dim=-1) @ F.normalize(out["text_latent"], dim=-1).T / w.tau
        vl = F.cross_entropy(logits, torch.arange(logits.shape[0], device=logits.device))
        aux = self._aux(tensordict, out, has_images)
        modality = has_images if has_images is not None else torch.ones(motion.shape[0], dtype=torch.bool,
                                                                        device=motion.device)
        disc = F.binary_cross_entropy_with_logits(self.model.discriminate(out["z"]), modality.float())
        goal = self._goal(tensordict, out["goal"], has_images)
        pointer = self._pointer(tensordict, out.get("ego_keypoints"), has_images, recon)
        terms = {"recon": recon, "kl": kl, "pc": pc, "vl": vl, "aux": aux, "disc": disc, "goal": goal,
                 "pointer": pointer}
        result = {f"loss_{name}": weights[name] * (kl_cost if name == "kl" else value)
                  for name, value in terms.items()}
        result.update({f"raw_{name}": value.detach() for name, value in terms.items()})
        result.update({f"weight_{name}": torch.tensor(value) for name, value in weights.items()})
        result["phase"] = torch.tensor(1 if w.curriculum and int(self.step) < w.phase1_steps else 2)
        return TensorDict(result)

    def _aux(self, tensordict: TensorDictBase, out: dict, has_images: torch.Tensor | None) -> torch.Tensor:
        k, w = self.tensor_keys, self.weights
        classification = F.cross_entropy(out["task_logits"], tensordict.get(k.task_id))
        target = out["target"]
        with_z = (out["recon"] - target).square().mean()
        without_z = (self.model.decode(torch.zeros_like(out["z"]), out["text_feature"]) - target).square().mean()
        zuse = F.relu(w.zuse_margin - (without_z - with_z))
        sigma = torch.log(out["sigma_prior"]).square().mean()
        return w.classification * classification + w.zuse * zuse + w.sigma * sigma

    def _goal(self, tensordict: TensorDictBase, predicted: torch.Tensor, has_images: torch.Tensor | None):
        """MSE of the goal head on the samples with images and a goal (0 when there are none)."""
        k = self.tensor_keys
        goal = tensordict.get(k.goal, None) if self.weights.goal != 0 else None
        use = torch.zeros(predicted.shape[0], dtype=torch.bool, device=predicted.device)
        if goal is not None:
            use = tensordict.get(k.goal_valid, ~use) & (has_images if has_images is not None else ~use)
        if not use.any():
            return predicted.sum() * 0.0
        return (predicted[use] - goal[use]).square().sum(-1).mean()

    def _pointer(self, tensordict: TensorDictBase, keypoints: torch.Tensor | None, has_images: torch.Tensor | None,
                 like: torch.Tensor) -> torch.Tensor:
        """Squared image-plane error of the ego view's first keypoint (``keypoints [B, K, 2]``) to the named
        object, on the samples with images where it is in view (0 when there are none, or no keypoints)."""
        k = self.tensor_keys
        target = tensordict.get(k.goal_pixel, None) if self.weights.pointer != 0 else None
        if target is None or keypoints is None:
            return like * 0.0
        use = tensordict.get(k.goal_pixel_valid)
        if has_images is not None:
            use = use & has_images
        if not use.any():
            return keypoints.sum() * 0.0
        return (keypoints[use, 0] - target[use]).square().sum(-1).mean()
