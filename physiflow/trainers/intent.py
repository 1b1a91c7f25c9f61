"""Stage 2: train the intent CVAE on a generated VLA dataset with the two-phase curriculum."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from torchrl.record.loggers import Logger
from tqdm import tqdm

from physiflow.data.vla_dataset import VLADataset
from physiflow.losses.common import total_loss
from physiflow.losses.intent import CurriculumWeights, CVAECurriculumLoss
from physiflow.modules.intent import IntentCVAE, IntentCVAEConfig
from physiflow.trainers import optimisation_step

TINY_TOWERS = {"vision_config": {"hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 2,
                                 "num_attention_heads": 2},
               "text_config": {"hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 2,
                               "num_attention_heads": 2, "vocab_size": 128, "max_position_embeddings": 16}}
TINY_PATCH_GRID = 8  # tiny vision towers cut each view into an 8 x 8 grid of patches, whatever the image size


def tiny_towers(image_size: int) -> dict:
    """Tower configs for tests and CPU-scale runs (no download): :data:`TINY_TOWERS` with the patch size that
    cuts an ``image_size`` view into :data:`TINY_PATCH_GRID` x :data:`TINY_PATCH_GRID` patches."""
    if image_size % TINY_PATCH_GRID:
        raise ValueError(f"image_size must be a multiple of {TINY_PATCH_GRID} for the tiny towers, got {image_size}")
    vision = {**TINY_TOWERS["vision_config"], "patch_size": image_size // TINY_PATCH_GRID}
    return {"vision_config": vision, "text_config": dict(TINY_TOWERS["text_config"])}


def prepare_samples(dataset: VLADataset, tokenizer) -> TensorDict:
    """Model inputs of every sample, a TensorDict ``[N]`` under :class:`CVAECurriculumLoss`'s default keys:
    uint8 views ``[N, S, S, 3]`` (the model converts each batch), tokens, raw motion increments ``[N, H, 38]``
    with their mask (``"motion_mask"``), task, episode (``"episode"``), modality, the robot's odometry since the
    episode's start (``"odometry" [N, 4]``), the goal and where its object is in the ego image
    (:meth:`~physiflow.data.vla_dataset.VLADataset.ego_goal_pixels`)."""
    data, k = dataset.data, CVAECurriculumLoss.default_keys()
    tokens = tokenizer(dataset.instructions)
    states = torch.cat([data["state_heading"][:, None], data["motion"]], dim=1)
    out = {k.ego: data["pixels", "ego"].contiguous(), k.exo: data["pixels", "exo"].contiguous(),
           k.input_ids: tokens["input_ids"], k.attention_mask: tokens["attention_mask"],
           k.motion: states.diff(dim=1) * data["motion_mask"][..., None], "motion_mask": data["motion_mask"],
           k.task_id: data["task_id"], "episode": data["episode"], k.has_images: data["has_images"],
           k.odometry: dataset.odometry()}
    if "goal" in data.keys():
        uv, in_view = dataset.ego_goal_pixels()
        out.update({k.goal: data["goal"], k.goal_valid: data["goal_valid"], k.goal_pixel: uv,
                    k.goal_pixel_valid: in_view})
    return TensorDict(out, batch_size=[len(data["task_id"])])


def encode_samples(model: IntentCVAE, samples: TensorDictBase, *, keypoints: bool = False) -> tuple:
    """``model.encode`` on samples under :class:`CVAECurriculumLoss`'s default keys: (fused ``[B, D]``,
    text ``[B, D]``), and with ``keypoints`` the ego keypoints ``[B, K, 2]`` too (``None`` without the keypoint
    tower; :meth:`IntentCVAE.encode_with_keypoints`)."""
    k = CVAECurriculumLoss.default_keys()
    encode = model.encode_with_keypoints if keypoints else model.encode
    return encode(samples[k.ego], samples[k.exo], samples[k.input_ids], samples[k.attention_mask],
                  samples.get(k.has_images, None), samples.get(k.odometry, None))


@dataclass(frozen=True)
class ViewAugmentation:
    """Per-batch augmentation of the uint8 views in stage 2: a random translation of up to ``shift_px`` pixels
    (edge pixels repeated) and a random brightness factor in ``1 ± brightness``, drawn per image. Hue is left
    alone: the instructions name colours."""

    shift_px: int = 0
    brightness: float = 0.0

    def __post_init__(self):
        if self.shift_px < 0 or not 0.0 <= self.brightness < 1.0:
            raise ValueError(f"ViewAugmentation: shift_px must be >= 0 and brightness in [0, 1), got {self}")

    @property
    def active(self) -> bool:
        return self.shift_px > 0 or self.brightness > 0

    def __call__(self, images: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """uint8 ``[B, H, W, 3]`` -> augmented uint8 ``[B, H, W, 3]``."""
        batch, height, width, _ = images.shape
        out = images
        if self.shift_px > 0:
            k = self.shift_px
            padded = F.pad(images.permute(0, 3, 1, 2).float(), (k, k, k, k), mode="replicate")
            dy, dx = (torch.randint(0, 2 * k + 1, (2, batch), generator=generator))
            rows = (dy[:, None] + torch.arange(height)[None, :])[:, None, :, None].expand(-1, 3, -1, width + 2 * k)
            shifted = padded.gather(2, rows)
            cols = (dx[:, None] + torch.arange(width)[None, :])[:, None, None, :].expand(-1, 3, height, -1)
            out = shifted.gather(3, cols).permute(0, 2, 3, 1)
        if self.brightness > 0:
            factor = 1.0 + self.brightness * (2 * torch.rand(batch, 1, 1, 1, generator=generator) - 1)
            out = out.float() * factor
        return out.round().clamp(0, 255).to(torch.uint8)


@dataclass(frozen=True)
class OdometryNoise:
    """Per-sample perturbation of the odometry input in stage 2 (``[B, 4]``: x, y in the start's heading frame,
    the turned heading, the time; :func:`~physiflow.modules.chunking.odometry`): Gaussian offsets of ``xy`` m
    and ``heading`` rad and a time scale drawn in ``1 ± time_scale``; the targets stay the true ones.

    On the ground-truth motions the views and the odometry agree exactly, so the intent may read the goal from
    the odometry, the time and the instruction instead of the views, and in closed loop, where the robot departs
    from those motions, it then says where the goal would be on the ground-truth path. Odometry that is only
    roughly right keeps the coarse progress and leaves the precise goal to the views. All zero: off."""

    xy: float = 0.0
    heading: float = 0.0
    time_scale: float = 0.0

    def __post_init__(self):
        if self.xy < 0 or self.heading < 0 or not 0.0 <= self.time_scale < 1.0:
            raise ValueError(f"OdometryNoise: xy and heading must be >= 0 and time_scale in [0, 1), got {self}")

    @property
    def active(self) -> bool:
        return self.xy > 0 or self.heading > 0 or self.time_scale > 0

    def __call__(self, odometry: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """``[B, 4]`` -> perturbed ``[B, 4]`` (a new tensor)."""
        batch = odometry.shape[0]
        noise = torch.randn(batch, 3, generator=generator)
        scale = 1.0 + self.time_scale * (2 * torch.rand(batch, generator=generator) - 1)
        out = odometry.clone()
        out[:, :2] += self.xy * noise[:, :2].to(odometry)
        out[:, 2] += self.heading * noise[:, 2].to(odometry)
        out[:, 3] *= scale.to(odometry)
        return out


def split_by_episode(samples: TensorDictBase, val_episodes: set[int]) -> tuple[TensorDictBase, TensorDictBase]:
    """(training, validation) samples; validation = the samples of ``val_episodes``."""
    val = torch.tensor([int(e) in val_episodes for e in samples["episode"]])
    return samples[~val], samples[val]


def train_intent(samples: TensorDictBase, *, steps: int, batch_size: int = 32, image_size: int = 64, siglip=None,
                 model_kw: dict | None = None, loss_kw: dict | None = None, seed: int = 0, lr: float = 3e-4,
                 progress: bool = True, logger: Logger | None = None, log_every: int = 50,
                 augmentation: ViewAugmentation | None = None,
                 odometry_noise: OdometryNoise | None = None) -> IntentCVAE:
    """An :class:`IntentCVAE` (tiny towers unless ``siglip`` names real weights) trained ``steps`` AdamW steps;
    the motion statistics are fitted on ``samples`` first, and the curriculum's phase 1 and warm-up take a
    third of the steps each. ``samples``: :func:`prepare_samples`' TensorDict. ``logger`` (a torchrl logger)
    gets every ``loss_*``/``raw_*`` entry; ``augmentation`` is applied to the views of each batch and
    ``odometry_noise`` to its odometry (:class:`OdometryNoise`; a model without odometry refuses it)."""
    torch.manual_seed(seed)
    model_kw = model_kw or {}
    towers = {} if siglip else tiny_towers(image_size)
    if model_kw.get("vision_tower", "siglip") != "siglip":
        towers.pop("vision_config", None)  # the tiny SigLIP vision sizes do not apply to another tower
    config = IntentCVAEConfig(image_size=image_size, **{**towers, **model_kw})
    model = IntentCVAE(config, pretrained=siglip)
    weights = CurriculumWeights(**{"phase1_steps": steps // 3, "warmup_steps": steps // 3, **(loss_kw or {})})
    loss = CVAECurriculumLoss(model, weights)
    keys = loss.tensor_keys
    model.fit_motion_statistics(samples[keys.motion], samples.get("motion_mask", None))
    if config.odometry:
        model.fit_odometry_statistics(samples[keys.odometry])
    elif odometry_noise is not None and odometry_noise.active:
        raise ValueError("odometry_noise: the intent reads no odometry (IntentCVAEConfig.odometry=False)")
    optimizer = torch.optim.AdamW([p for p in loss.parameters() if p.requires_grad], lr=lr)
    generator = torch.Generator().manual_seed(seed)
    for step in tqdm(range(steps), desc="intent CVAE", disable=not progress):
        batch = samples[torch.randint(0, samples.shape[0], (batch_size,), generator=generator)]
        if augmentation is not None and augmentation.active:
            for view in (keys.ego, keys.exo):
                batch[view] = augmentation(batch[view], generator)
        if odometry_noise is not None and odometry_noise.active:
            batch[keys.odometry] = odometry_noise(batch[keys.odometry], generator)
        out = curriculum_step(loss, optimizer, batch)
        if logger is not None and step % log_every == 0:
            for key, value in out.items():
                if key.startswith(("loss_", "raw_")):
                    logger.log_scalar(f"intent/{key}", float(value), step=step)
    return model.eval()


def curriculum_step(loss: CVAECurriculumLoss, optimizer: torch.optim.Optimizer, batch) -> TensorDict:
    """One optimisation step on the sum of the loss's ``loss_*`` entries, then one step of its schedule;
    returns the loss's output."""
    out = loss(batch)
    optimisation_step(total_loss(out), optimizer)
    loss.step_schedule()
    return out


@torch.no_grad()
def prior_latents(model: IntentCVAE, samples: TensorDictBase, *, batch_size: int = 256) -> torch.Tensor:
    """The prior mean ``z_vl [N, D]`` of every sample (what the flow model is conditioned on at inference)."""
    model.eval()
    return torch.cat([model.prior(encode_samples(model, part)[0])[0] for part in samples.split(batch_size)])


@torch.no_grad()
def posterior_latents(model: IntentCVAE, samples: TensorDictBase, *, batch_size: int = 256) -> torch.Tensor:
    """The posterior mean ``[N, D]`` of every sample given its true future motion (what the CVAE's decoder
    reproduces the future from)."""
    return prior_and_posterior_latents(model, samples, batch_size=batch_size)[1]


@torch.no_grad()
def prior_and_posterior_latents(model: IntentCVAE, samples: TensorDictBase, *,
                                batch_size: int = 256) -> tuple[torch.Tensor, torch.Tensor]:
    """``(prior mean, posterior mean)``, each ``[N, D]``, of every sample in one pass (the posterior reads the
    prior's mean)."""
    model.eval()
    motion_key = CVAECurriculumLoss.default_keys().motion
    priors, posteriors = [], []
    for part in samples.split(batch_size):
        feature, _ = encode_samples(model, part)
        prior = model.prior(feature)[0]
        priors.append(prior)
        posteriors.append(model.posterior(feature, model.standardize(part[motion_key]), prior)[0])
    return torch.cat(priors), torch.cat(posteriors)
