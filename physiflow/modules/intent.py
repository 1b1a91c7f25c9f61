"""``IntentCVAE``: the residual CVAE of the paper's "Neocortical brain" (vision + language -> z_vl).

* Towers: SigLIP vision (ego and exo views) and SigLIP text, loaded with ``from_pretrained`` (a model id
  such as ``google/siglip-base-patch16-224`` or a local directory) or built from configs; frozen, with
  LoRA adapters (peft) on their attention projections unless ``use_lora=False``. ``vision_tower="keypoints"``
  replaces the vision tower by a :class:`~physiflow.modules.vision.KeypointVisionTower` trained from scratch
  (instruction-conditioned spatial-softmax keypoints, for CPU-sized models without pretrained weights);
  ``ego_ground=True`` adds to each ego keypoint's token its ray and floor point through the known ego camera.
* A fusion transformer over ``[ego tokens, exo tokens, text tokens]`` (patch tokens optionally average-pooled
  ``vision_pool`` x ``vision_pool``) (a learned "no image" token stands in
  for language-only samples) gives a pooled vision-language feature.
* Prior ``p(z | V, T) = N(mu_rho, sigma_rho^2)``; posterior encoder ``q(mu_E, sigma_E | V, T, m_{t+1:t+H})``;
  residual posterior ``mu_post = mu_rho + mu_E``, ``sigma_post = sigma_E``. ``z_vl`` is sampled from the
  posterior in training and from the prior at inference.
* A motion decoder reconstructs the motion increments ``[H, 38]`` from ``z`` and the text feature scaled by
  ``text_scale``; a modality discriminator behind gradient reversal; an instruction (task) classifier; a goal
  head (the task's goal point in the robot's heading frame from the prior mean).
* Motion increments are standardised per feature with statistics fitted on the training set
  (:meth:`IntentCVAE.fit_motion_statistics`, stored with the weights): the posterior reads and the decoder
  writes standardised increments, so every feature weighs the same in the reconstruction and against the KL.

Shapes: images ``[B, 3, S, S]`` float in [-1, 1] or uint8 ``[B, H, W, 3]`` (converted by :func:`preprocess_images`),
``input_ids``/``attention_mask`` ``[B, L]``, ``motion`` increments ``[B, H, 38]``, ``has_images [B]`` bool,
``odometry [B, 4]`` (:func:`~physiflow.modules.chunking.odometry`; only with ``config.odometry``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.nn.functional as F
from tensordict.nn import TensorDictModule
from torch import nn
from transformers import SiglipTextConfig, SiglipTextModel, SiglipVisionConfig, SiglipVisionModel

from physiflow.modules.checkpoint import config_from_dict, load_weights, read_checkpoint_config, save_checkpoint
from physiflow.modules.chunking import ODOMETRY_DIM
from physiflow.modules.tokenizer import PAD
from physiflow.modules.vision import GROUND_FEATURES, KeypointTowerConfig, KeypointVisionTower, ego_ground_features
from physiflow.motion.tasks import NUM_TASKS

DEFAULT_SIGLIP = "google/siglip-base-patch16-224"
INTENT_IN_KEYS = (("pixels", "ego"), ("pixels", "exo"), "instruction", ("observation", "odometry"))
"""The inference path's inputs in the scene env (the last only for a model with ``config.odometry``)."""


@dataclass
class IntentCVAEConfig:
    """Sizes and switches of the intent CVAE (the Table I ablations are switches here and in the loss)."""

    latent_dim: int = 256
    fusion_dim: int = 256
    fusion_layers: int = 2
    fusion_heads: int = 4
    horizon: int = 10
    motion_dim: int = 38
    num_tasks: int = NUM_TASKS  # the auxiliary task classifier's classes (task ids)
    use_lora: bool = True
    lora_rank: int = 8
    lora_alpha: int = 16
    lora_targets: tuple[str, ...] = ("q_proj", "v_proj")
    text_scale: float = 1.0  # text-conditioning scale of the motion decoder (0 = ablation "text scale 0")
    image_size: int = 224
    # the scenes' ego camera the views come from (None: the G1 MJCF's mount, 47.6 degrees down, fovy 58)
    ego_pitch_deg: float | None = None
    ego_fovy_deg: float | None = None
    vision_pool: int = 1  # average-pool the patch grid by this factor before fusion (fewer fusion tokens)
    # "siglip": the SigLIP vision tower (frozen, LoRA); "keypoints": a KeypointVisionTower trained from scratch,
    # conditioned on the instruction (its vision_config: KeypointTowerConfig fields)
    vision_tower: str = "siglip"
    goal_dim: int = 2  # the goal head's output (a point in the robot's heading frame)
    # ours, not the paper's: the robot's odometry since the instruction (chunking.odometry) as one more fusion
    # token, so that the prior knows how far a turn or a walk has gone (False: the paper's views + text)
    odometry: bool = False
    # ours: each ego keypoint's token also reads where its image position looks in the robot's heading frame
    # through the known ego camera (vision.ego_ground_features: the ray and its floor point), so that "how far
    # ahead and to the side" is a linear read-out (keypoint tower only; needs ego_pitch_deg and ego_fovy_deg)
    ego_ground: bool = False
    motion_std_floor: float = 1e-4  # smallest standard deviation used to standardise an increment feature
    vision_config: dict = field(default_factory=dict)  # SiglipVisionConfig kwargs (tiny configs for tests)
    text_config: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.vision_tower not in VISION_TOWERS:
            raise ValueError(f"vision_tower must be one of {list(VISION_TOWERS)}, got {self.vision_tower!r}")
        if self.vision_tower == "keypoints" and self.vision_pool != 1:
            raise ValueError(f"vision_pool={self.vision_pool}: the keypoint tower has no patch grid to pool (use 1)")
        if self.ego_ground and (self.vision_tower != "keypoints" or None in (self.ego_pitch_deg, self.ego_fovy_deg)):
            raise ValueError("ego_ground=True needs vision_tower='keypoints' and the ego camera's ego_pitch_deg and "
                             f"ego_fovy_deg, got {self.vision_tower!r}, {self.ego_pitch_deg}, {self.ego_fovy_deg}")


VISION_TOWERS = ("siglip", "keypoints")


class GradientReversal(torch.autograd.Function):
    """Identity forward, ``-scale * grad`` backward (Ganin & Lempitsky)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, scale: float) -> torch.Tensor:
        ctx.scale = scale
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        return -ctx.scale * grad, None


def preprocess_images(images: torch.Tensor, *, size: int, key: str = "pixels") -> torch.Tensor:
    """uint8 ``[B, size, size, 3]`` -> float ``[B, 3, size, size]`` in [-1, 1] (SigLIP's mean 0.5, std 0.5). Views
    of another size are refused (a ``ValueError`` naming both sizes), not resized: a model reads views of the size
    it was trained on (render them at that size, ``PhysiFlowSystem.scene_views``)."""
    if images.dtype != torch.uint8 or images.dim() != 4 or images.shape[-1] != 3:
        raise ValueError(f"{key}: expected uint8 images [B, H, W, 3], got {images.dtype} {tuple(images.shape)}")
    if tuple(images.shape[1:3]) != (size, size):
        raise ValueError(f"{key}: views of {images.shape[1]}x{images.shape[2]} pixels; this model was trained on "
                         f"{size}x{size}")
    return images.permute(0, 3, 1, 2).float() / 255.0 * 2.0 - 1.0


WORD_TOKEN_IDS = {"pad_token_id": PAD, "bos_token_id": None, "eos_token_id": None}
"""The special ids of the built-in :class:`~physiflow.modules.tokenizer.WordTokenizer` (padding only; no start or
end token), given to a text tower built from a config so that its ids lie inside its vocabulary."""


def load_towers(config: IntentCVAEConfig, pretrained: str | Path | None) -> tuple[nn.Module, nn.Module]:
    """Vision and text towers: SigLIP's from ``pretrained`` (id or directory), or from the config's dicts; with
    ``vision_tower="keypoints"`` a fresh :class:`KeypointVisionTower` (conditioned on the fused text feature)."""
    if pretrained is not None:
        text = SiglipTextModel.from_pretrained(str(pretrained))
        vision = SiglipVisionModel.from_pretrained(str(pretrained)) if config.vision_tower == "siglip" else None
    else:
        text = SiglipTextModel(SiglipTextConfig(**_special_ids_in_vocabulary(config.text_config)))
        vision = (SiglipVisionModel(SiglipVisionConfig(image_size=config.image_size, **config.vision_config))
                  if config.vision_tower == "siglip" else None)
    if vision is None:
        vision = KeypointVisionTower(KeypointTowerConfig(**config.vision_config), condition_dim=config.fusion_dim)
    return vision, text


def _special_ids_in_vocabulary(text_config: dict) -> dict:
    """``text_config`` with its special token ids inside its vocabulary: an id that lies outside (SigLIP's
    defaults, 49406 and 49407, in a small built-in vocabulary) takes the built-in tokenizer's
    (:data:`WORD_TOKEN_IDS`); the token embeddings do not read them."""
    merged = {**WORD_TOKEN_IDS, **text_config}
    vocabulary = merged.get("vocab_size", SiglipTextConfig.vocab_size)  # the class default, no instance
    return {k: WORD_TOKEN_IDS[k] if k in WORD_TOKEN_IDS and v is not None and not 0 <= v < vocabulary else v
            for k, v in merged.items()}


def _freeze_with_lora(tower: nn.Module, config: IntentCVAEConfig) -> nn.Module:
    for p in tower.parameters():
        p.requires_grad_(False)
    if not config.use_lora:
        return tower
    from peft import LoraConfig, get_peft_model

    return get_peft_model(tower, LoraConfig(r=config.lora_rank, lora_alpha=config.lora_alpha,
                                            target_modules=list(config.lora_targets), lora_dropout=0.0))


def _mlp(in_dim: int, out_dim: int, hidden: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(),
                         nn.Linear(hidden, out_dim))


class IntentCVAE(nn.Module):
    """See the module docstring. ``pretrained``: SigLIP id or directory (None: towers from the config)."""

    def __init__(self, config: IntentCVAEConfig | None = None, *, pretrained: str | Path | None = None):
        super().__init__()
        self.config = c = config or IntentCVAEConfig()
        vision, text = load_towers(c, pretrained)
        self.text = _freeze_with_lora(text, c)
        self.vision = _freeze_with_lora(vision, c) if c.vision_tower == "siglip" else vision
        vis_dim = vision.config.hidden_size if c.vision_tower == "siglip" else vision.hidden_size
        txt_dim = text.config.hidden_size
        d = c.fusion_dim
        self.vision_proj, self.text_proj = nn.Linear(vis_dim, d), nn.Linear(txt_dim, d)
        self.view_embed = nn.Parameter(torch.zeros(3, d))  # ego, exo, text
        self.no_image = nn.Parameter(torch.zeros(1, 1, d))
        layer = nn.TransformerEncoderLayer(d, c.fusion_heads, 4 * d, batch_first=True, norm_first=True, dropout=0.0)
        self.fusion = nn.TransformerEncoder(layer, c.fusion_layers, enable_nested_tensor=False)
        self.prior_head = _mlp(d, 2 * c.latent_dim, d)
        motion_in = c.horizon * c.motion_dim
        self.posterior_head = _mlp(d + motion_in, 2 * c.latent_dim, d)
        self.decoder = _mlp(c.latent_dim + d, motion_in, 2 * d)
        self.text_latent = nn.Linear(d, c.latent_dim)  # text embedding in latent space for InfoNCE
        self.discriminator = _mlp(c.latent_dim, 1, d)
        self.classifier = nn.Linear(c.latent_dim, c.num_tasks)
        self.goal_head = nn.Linear(c.latent_dim, c.goal_dim)
        self.register_buffer("motion_mean", torch.zeros(c.motion_dim))
        self.register_buffer("motion_std", torch.ones(c.motion_dim))
        if c.odometry:
            self.odometry_proj = _mlp(ODOMETRY_DIM, d, d)
            self.register_buffer("odometry_mean", torch.zeros(ODOMETRY_DIM))
            self.register_buffer("odometry_std", torch.ones(ODOMETRY_DIM))
        if c.ego_ground:
            self.ground_proj = nn.Linear(GROUND_FEATURES, d)

    @property
    def scene_views(self) -> dict:
        """The scene settings of the views this model reads (``SceneConfig``/``VLADatasetConfig`` fields):
        ``image_size``, ``ego_pitch_deg``, ``ego_fovy_deg``."""
        c = self.config
        return {"image_size": c.image_size, "ego_pitch_deg": c.ego_pitch_deg, "ego_fovy_deg": c.ego_fovy_deg}

    # ----------------------------------------------------------------- motion statistics
    @torch.no_grad()
    def fit_motion_statistics(self, motion: torch.Tensor, mask: torch.Tensor | None = None) -> None:
        """Per-feature mean and standard deviation of the increments ``motion [N, H, 38]`` over the frames where
        ``mask [N, H]`` is true (all by default); the deviation is floored at ``motion_std_floor``."""
        if motion.dim() != 3 or motion.shape[-1] != self.config.motion_dim:
            raise ValueError(f"motion: expected [N, H, {self.config.motion_dim}], got {tuple(motion.shape)}")
        frames = motion[mask] if mask is not None else motion.reshape(-1, motion.shape[-1])
        if frames.shape[0] < 2:
            raise ValueError(f"motion: need at least 2 valid frames to fit statistics, got {frames.shape[0]}")
        self.motion_mean.copy_(frames.mean(0))
        self.motion_std.copy_(frames.std(0).clamp_min(self.config.motion_std_floor))

    @torch.no_grad()
    def fit_odometry_statistics(self, odometry: torch.Tensor) -> None:
        """Per-feature mean and standard deviation of ``odometry [N, 4]`` (what the odometry token reads
        standardised); a model without the odometry input refuses."""
        if not self.config.odometry:
            raise ValueError("fit_odometry_statistics: this model has no odometry input (config.odometry=False)")
        if odometry.dim() != 2 or odometry.shape[-1] != ODOMETRY_DIM or odometry.shape[0] < 2:
            raise ValueError(f"odometry: expected [N >= 2, {ODOMETRY_DIM}], got {tuple(odometry.shape)}")
        self.odometry_mean.copy_(odometry.mean(0))
        self.odometry_std.copy_(odometry.std(0).clamp_min(1e-3))

    def standardize(self, motion: torch.Tensor) -> torch.Tensor:
        """Raw increments ``[..., 38]`` -> standardised (what the posterior reads and the decoder writes)."""
        return (motion - self.motion_mean) / self.motion_std

    def destandardize(self, motion: torch.Tensor) -> torch.Tensor:
        """Standardised increments ``[..., 38]`` (e.g. :meth:`decode`'s output) -> raw."""
        return motion * self.motion_std + self.motion_mean

    # ----------------------------------------------------------------- encoders
    def _view_tokens(self, images: torch.Tensor | None, has_images: torch.Tensor, view: int, batch: int,
                     text_feature: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``[B, P, D]`` tokens of one view (``text_feature [B, D]`` conditions the keypoint tower) and, for the
        keypoint tower, its keypoints' image positions ``[B, K, 2]`` (else ``None``)."""
        if images is None:
            return self.no_image.expand(batch, 1, -1), None
        if images.dtype == torch.uint8:
            images = preprocess_images(images, size=self.config.image_size, key=("ego", "exo")[view])
        keypoints = None
        if self.config.vision_tower == "keypoints":
            patches = self.vision(images, text_feature)
            keypoints = patches[..., :2]
        else:
            patches = self._pool(self.vision(pixel_values=images).last_hidden_state)
        tokens = self.vision_proj(patches) + self.view_embed[view]
        if view == 0 and self.config.ego_ground:
            c = self.config
            tokens = tokens + self.ground_proj(ego_ground_features(keypoints, pitch_deg=c.ego_pitch_deg,
                                                                   fovy_deg=c.ego_fovy_deg))
        return torch.where(has_images[:, None, None], tokens, self.no_image.expand_as(tokens)), keypoints

    def _pool(self, tokens: torch.Tensor) -> torch.Tensor:
        """Average ``vision_pool`` x ``vision_pool`` neighbourhoods of the square patch grid ``[B, P, C]``."""
        k = self.config.vision_pool
        if k == 1:
            return tokens
        side = math.isqrt(tokens.shape[1])
        if side * side != tokens.shape[1] or side % k:
            raise ValueError(f"vision_pool={k} needs a square patch grid divisible by it, got {tokens.shape[1]} "
                             "patches")
        grid = tokens.transpose(1, 2).reshape(tokens.shape[0], -1, side, side)
        return F.avg_pool2d(grid, k).flatten(2).transpose(1, 2)

    def _odometry_tokens(self, odometry: torch.Tensor | None, batch: int) -> list[torch.Tensor]:
        """``[B, 1, D]`` from ``odometry [B, 4]`` when the model reads it (else nothing)."""
        if not self.config.odometry:
            return []
        if odometry is None or odometry.shape != (batch, ODOMETRY_DIM):
            raise ValueError(f"odometry: this model reads the robot's odometry [B, {ODOMETRY_DIM}] (config.odometry"
                             f"=True), got {None if odometry is None else tuple(odometry.shape)}")
        standard = (odometry.to(self.odometry_mean.dtype) - self.odometry_mean) / self.odometry_std
        return [self.odometry_proj(standard)[:, None]]

    def encode(self, ego, exo, input_ids, attention_mask, has_images=None, odometry=None) -> tuple[torch.Tensor,
                                                                                                  torch.Tensor]:
        """Fused vision-language feature ``[B, D]`` and the text feature ``[B, D]`` (``odometry [B, 4]``: needed
        when ``config.odometry``)."""
        fused, text_feature, _ = self.encode_with_keypoints(ego, exo, input_ids, attention_mask, has_images, odometry)
        return fused, text_feature

    def encode_with_keypoints(self, ego, exo, input_ids, attention_mask, has_images=None, odometry=None):
        """:meth:`encode`'s two features and the ego view's keypoint image positions ``[B, K, 2]`` (in [-1, 1],
        as :func:`~physiflow.envs.scene_layout.image_coordinates`; ``None`` without the keypoint tower or views)."""
        batch = input_ids.shape[0]
        if has_images is None:
            has_images = torch.ones(batch, dtype=torch.bool, device=input_ids.device)
        text_tokens = self.text_proj(self.text(input_ids=input_ids, attention_mask=attention_mask).last_hidden_state)
        text_tokens = text_tokens + self.view_embed[2]
        text_keep = attention_mask.unsqueeze(-1).to(text_tokens.dtype)
        text_feature = (text_tokens * text_keep).sum(1) / text_keep.sum(1).clamp_min(1)
        (ego_tokens, ego_keypoints), (exo_tokens, _) = (
            self._view_tokens(images, has_images, view, batch, text_feature) for view, images in enumerate((ego, exo)))
        tokens = torch.cat([ego_tokens, exo_tokens, *self._odometry_tokens(odometry, batch), text_tokens], dim=1)
        n_vis = tokens.shape[1] - text_tokens.shape[1]
        pad = torch.cat([torch.zeros(batch, n_vis, dtype=torch.bool, device=tokens.device), attention_mask == 0], 1)
        fused = self.fusion(tokens, src_key_padding_mask=pad)
        keep = (~pad).unsqueeze(-1).to(fused.dtype)
        return (fused * keep).sum(1) / keep.sum(1), text_feature, ego_keypoints

    @staticmethod
    def _gaussian(params: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu, log_sigma = params.chunk(2, dim=-1)
        return mu, log_sigma.clamp(-7.0, 3.0).exp()

    def prior(self, feature: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self._gaussian(self.prior_head(feature))

    def posterior(self, feature, motion, mu_prior) -> tuple[torch.Tensor, torch.Tensor]:
        """Residual posterior: ``mu_post = mu_rho + mu_E``, ``sigma_post = sigma_E``; ``motion``: standardised
        increments ``[B, H, 38]``."""
        mu_e, sigma_e = self._gaussian(self.posterior_head(torch.cat([feature, motion.flatten(1)], -1)))
        return mu_prior + mu_e, sigma_e

    def decode(self, z: torch.Tensor, text_feature: torch.Tensor) -> torch.Tensor:
        """Standardised motion increments ``[B, H, 38]`` from ``z`` and the text feature scaled by ``text_scale``."""
        out = self.decoder(torch.cat([z, self.config.text_scale * text_feature], dim=-1))
        return out.view(-1, self.config.horizon, self.config.motion_dim)

    def discriminate(self, z: torch.Tensor, *, reversal: float = 1.0) -> torch.Tensor:
        """Modality logit (vision-language vs language-only) behind a gradient-reversal layer."""
        return self.discriminator(GradientReversal.apply(z, reversal)).squeeze(-1)

    # ----------------------------------------------------------------- paths
    def named_outputs(self, fused: torch.Tensor, keypoints: torch.Tensor | None, odometry: torch.Tensor | None
                      ) -> dict[str, torch.Tensor | None]:
        """The :data:`INTENT_OUTPUTS` of an encoding (:meth:`encode_with_keypoints`'s fused feature and keypoints
        ``[B, K, 2]``, and the odometry it read)."""
        return {"z_vl": self.prior(fused)[0], "feature": fused, "odometry": odometry,
                "keypoints": None if keypoints is None else keypoints.flatten(1)}

    def infer(self, ego, exo, input_ids, attention_mask, odometry=None, *, sample: bool = False) -> torch.Tensor:
        """The 10 Hz inference path (prior only): ``z_vl [B, latent]`` (the prior mean unless ``sample``)."""
        feature, _ = self.encode(ego, exo, input_ids, attention_mask, odometry=odometry)
        mu, sigma = self.prior(feature)
        return mu + sigma * torch.randn_like(mu) if sample else mu

    def inference_module(self, *, tokenizer=None, in_keys=None, out_keys=("z_vl",)) -> TensorDictModule:
        """The 10 Hz inference path as a ``TensorDictModule``: uint8 views, instruction text (and with
        ``config.odometry`` the robot's odometry) -> ``z_vl``. ``in_keys`` default: :data:`INTENT_IN_KEYS` (the
        scene env's keys), without its odometry key for a model that does not read it."""
        if in_keys is None:
            in_keys = INTENT_IN_KEYS if self.config.odometry else INTENT_IN_KEYS[:3]
        return TensorDictModule(IntentPrior(self, tokenizer=tokenizer), in_keys=list(in_keys), out_keys=list(out_keys))

    def forward(self, ego, exo, input_ids, attention_mask, motion, has_images=None,
                odometry=None) -> dict[str, torch.Tensor]:
        """The training path: every quantity the curriculum loss needs (``motion``: raw increments; ``target``:
        the same standardised, what ``recon*`` reconstruct; ``ego_keypoints``: the keypoint tower's ego
        keypoints ``[B, K, 2]``, ``None`` for another tower)."""
        feature, text_feature, ego_keypoints = self.encode_with_keypoints(ego, exo, input_ids, attention_mask,
                                                                          has_images, odometry)
        mu_prior, sigma_prior = self.prior(feature)
        target = self.standardize(motion)
        mu_post, sigma_post = self.posterior(feature, target, mu_prior)
        z = mu_post + sigma_post * torch.randn_like(mu_post)
        return {"mu_prior": mu_prior, "sigma_prior": sigma_prior, "mu_post": mu_post, "sigma_post": sigma_post,
                "z": z, "recon": self.decode(z, text_feature), "recon_prior": self.decode(mu_prior, text_feature),
                "recon_post_mean": self.decode(mu_post, text_feature), "text_latent": self.text_latent(text_feature),
                "task_logits": self.classifier(mu_prior), "goal": self.goal_head(mu_prior), "target": target,
                "text_feature": text_feature, "ego_keypoints": ego_keypoints}

    # ----------------------------------------------------------------- checkpoints
    def save(self, path: str | Path) -> Path:
        """Every weight (towers, adapters, heads) in safetensors, with the configuration as metadata."""
        config = dataclasses.asdict(self.config)
        config["vision_config"] = (_tower_config(self.vision) if self.config.vision_tower == "siglip"
                                   else dataclasses.asdict(self.vision.config))
        config["text_config"] = _tower_config(self.text)
        return save_checkpoint(self, path, kind="IntentCVAE", config=config)

    @classmethod
    def load(cls, path: str | Path, *, device: str | torch.device = "cpu") -> IntentCVAE:
        """A model saved by :meth:`save` (no download: the towers are rebuilt from the stored configs)."""
        config, _ = read_checkpoint_config(path, kind="IntentCVAE")
        return load_weights(cls(config_from_dict(IntentCVAEConfig, config, source=path)), path).to(device).eval()


def _tower_config(tower: nn.Module) -> dict:
    """The tower's configuration as constructor kwargs (what differs from the defaults, minus the image size)."""
    config = tower.get_base_model().config if hasattr(tower, "get_base_model") else tower.config
    known = config.to_dict()
    skip = {"image_size", "model_type", "transformers_version", "architectures", "dtype", "torch_dtype"}
    return {k: v for k, v in config.to_diff_dict().items() if k in known and k not in skip}


INTENT_OUTPUTS = ("z_vl", "feature", "keypoints", "odometry")
"""What :meth:`IntentPrior.outputs` returns: the prior mean ``z_vl [B, latent_dim]``, the fused vision-language
feature ``[B, fusion_dim]`` the prior is computed from, the ego view's keypoint positions ``[B, 2K]`` (the keypoint
tower only) and the odometry ``[B, 4]`` it read."""


class IntentPrior(nn.Module):
    """The prior path of an :class:`IntentCVAE` on raw inputs: ``(ego, exo, texts) -> z_vl [B, latent]``.

    ``ego``/``exo``: uint8 ``[B, H, W, 3]`` (resized to the model's image size); ``texts``: a list of ``B``
    instructions (or a tensordict ``NonTensorStack``), tokenised by ``tokenizer`` (default: the built-in
    word tokenizer; pass :func:`~physiflow.modules.tokenizer.load_tokenizer` of a SigLIP id for real weights).
    """

    def __init__(self, model: IntentCVAE, *, tokenizer=None):
        super().__init__()
        from physiflow.modules.tokenizer import load_tokenizer

        self.model = model
        self.tokenizer = tokenizer or load_tokenizer(None)

    def outputs(self, ego: torch.Tensor, exo: torch.Tensor, texts, odometry: torch.Tensor | None = None
                ) -> dict[str, torch.Tensor | None]:
        """Everything the path computes, by :data:`INTENT_OUTPUTS` name (``keypoints`` is ``None`` without the
        keypoint tower)."""
        texts = texts.tolist() if hasattr(texts, "tolist") else list(texts)
        size = self.model.config.image_size
        device = next(self.model.parameters()).device
        tokens = {k: v.to(device) for k, v in self.tokenizer(texts).items()}
        views = ((ego, "pixels/ego"), (exo, "pixels/exo"))
        images = [preprocess_images(x.to(device), size=size, key=k) for x, k in views]
        odometry = None if odometry is None else odometry.to(device)
        fused, _, keypoints = self.model.encode_with_keypoints(*images, tokens["input_ids"], tokens["attention_mask"],
                                                               odometry=odometry)
        return self.model.named_outputs(fused, keypoints, odometry)

    def forward(self, ego: torch.Tensor, exo: torch.Tensor, texts, odometry: torch.Tensor | None = None
                ) -> torch.Tensor:
        return self.outputs(ego, exo, texts, odometry)["z_vl"]
