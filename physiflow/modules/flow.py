"""Latent-conditioned motion generation on a small Gemma decoder (the paper's "Basal ganglionic brain").

Tokens ``[z_vl, s_t, m_1 ... m_H]`` (z_vl ``[B, 256]``, state s_t ``[B, 38]`` and motion frames ``[B, H, 38]``,
all in the robot's heading frame: x, y relative to the robot, height absolute, orientation relative to
its heading) — the paper's contract — or, with ``context_frames = K > 0``, ``[z_vl, s_t, p_1 ... p_K, m_1 ... m_H]``
with the K frames before s_t (``previous [B, K, 38]``, newest first, same frame), so that the motion's velocity
is an input instead of something the latent or the pose must imply. With ``frame_stride = k > 1`` the motion
tokens are the frames ``k, 2k, ..., Hk`` after s_t (a longer plan from as many tokens) and ``forward`` fills in
the 50 Hz frames between them. They are projected to the decoder width
and processed by ``transformers.GemmaModel`` over ``inputs_embeds``. Three generators share this backbone at
the same size:

* :class:`MotionFlowMatcher` — conditional flow matching, bidirectional attention; a time embedding on
  the noisy motion tokens; the head outputs the velocity field of the motion tokens only; sampling
  integrates from t = 1 (noise) to t = 0 with Euler or Heun. Its noise is, by default, correlated across
  frames like the data and kept to its top 4 frame components (``noise_prior``); the paper's white noise
  is ``MotionGeneratorConfig().with_white_noise()``.
* :class:`MotionDDPM` — epsilon prediction with the standard 100-step ancestral sampler (DDIM optional).
* :class:`MotionAutoregressive` — causal, frame by frame with a KV cache.

Motion and state features are standardised with statistics fitted on data (:meth:`fit_normalizer`) and
stored as buffers; all public inputs and outputs are in physical units.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from transformers import DynamicCache, GemmaConfig, GemmaModel

from physiflow.modules.checkpoint import config_from_dict, load_weights, read_checkpoint_config, save_checkpoint
from physiflow.modules.chunking import interpolate_tokens
from physiflow.robot.conventions import STATE_DIM


@dataclass
class MotionGeneratorConfig:
    """Sizes of the motion generator. :meth:`compact` (default) meets the CPU latency target;
    :meth:`paper_scale` matches a pi0-style ~300M-parameter Gemma action expert."""

    latent_dim: int = 256
    state_dim: int = STATE_DIM
    horizon: int = 10
    hidden_size: int = 128
    num_layers: int = 3
    num_heads: int = 4
    num_kv_heads: int = 1
    head_dim: int = 32
    intermediate_size: int = 384
    time_embed_dim: int = 64
    sample_steps: int = 5  # default ODE steps (flow matching)
    sample_temperature: float = 1.0  # scale of the initial noise: 1 = the learned distribution, < 1 = nearer its mode
    # classifier-free guidance (flow matching): velocity v(0) + w (v(z) - v(0)) against the null latent z = 0, for
    # a model trained with MotionChunkLoss(latent_dropout > 0); 1 = the conditional model alone (no extra pass)
    guidance_scale: float = 1.0
    motion_relative_to_state: bool = True  # frames as offsets from s_t, per-frame standardised (FeatureNormalizer)
    # flow matching's noise (DDPM and AR sample white noise whatever this says): "white" N(0, I) as in the
    # paper, or "data": correlated across frames like the normalised data (a data-dependent prior as in
    # PriorGrad; fit_normalizer estimates it). `python -m physiflow.bench flow` compares the choices.
    noise_prior: str = "data"
    noise_prior_rank: int | None = 4  # "data" only: keep the top-k frame components exactly, flow inside them
    # motion context: the frames before s_t as tokens after it (0: the paper's [z_vl, s_t, m]; 1: the frame
    # before, i.e. the motion's velocity, which the hierarchy keeps as its previous reference frame)
    context_frames: int = 0
    # 50 Hz frames between motion tokens: 1 = the paper's H consecutive frames (0.2 s planned); 5 = tokens at 10 Hz
    # (1 s planned), so that where the motion goes within a chunk depends on the intent and not on the pose alone.
    # ``forward`` returns the 50 Hz chunk [H * frame_stride, 38] (interpolate_tokens); ``sample`` the tokens
    frame_stride: int = 1
    # False: the paper's conditioning, the latent as one token that the motion tokens may attend to; True: an MLP of
    # the latent is also added to every motion token (as the time embedding is), so no chunk can leave it out
    latent_on_motion: bool = False

    def __post_init__(self):
        if self.frame_stride < 1:
            raise ValueError(f"frame_stride must be >= 1 (50 Hz frames between motion tokens), got {self.frame_stride}")
        if self.context_frames not in (0, 1):
            raise ValueError(f"context_frames must be 0 or 1 (the hierarchy keeps one previous reference frame), "
                             f"got {self.context_frames}")
        if self.noise_prior not in ("white", "data"):
            raise ValueError(f"noise_prior must be 'white' or 'data', got {self.noise_prior!r}")
        if self.noise_prior_rank is not None and self.noise_prior != "data":
            raise ValueError("noise_prior_rank needs noise_prior='data'")
        if self.guidance_scale < 0:
            raise ValueError(f"guidance_scale must be >= 0 (1: no guidance), got {self.guidance_scale}")
        if self.noise_prior_rank is not None and not 1 <= self.noise_prior_rank <= self.horizon:
            raise ValueError(f"noise_prior_rank must be in [1, horizon={self.horizon}], got {self.noise_prior_rank}")

    def with_white_noise(self) -> MotionGeneratorConfig:
        """This config with the paper's white noise ``N(0, I)`` (what DDPM and AR sample in any case)."""
        return replace(self, noise_prior="white", noise_prior_rank=None)

    @classmethod
    def compact(cls) -> MotionGeneratorConfig:
        return cls()

    @classmethod
    def paper_scale(cls) -> MotionGeneratorConfig:
        return cls(hidden_size=1024, num_layers=18, num_heads=8, num_kv_heads=1, head_dim=256,
                   intermediate_size=4096, time_embed_dim=256, sample_steps=10)

    @property
    def chunk_frames(self) -> int:
        """50 Hz frames of the chunk ``forward`` returns: ``horizon * frame_stride``."""
        return self.horizon * self.frame_stride

    @property
    def prefix_length(self) -> int:
        """Tokens before the motion: the latent, the state and the context frames."""
        return 2 + self.context_frames

    def gemma(self, *, bidirectional: bool) -> GemmaConfig:
        return GemmaConfig(vocab_size=1, hidden_size=self.hidden_size, intermediate_size=self.intermediate_size,
                           num_hidden_layers=self.num_layers, num_attention_heads=self.num_heads,
                           num_key_value_heads=self.num_kv_heads, head_dim=self.head_dim,
                           max_position_embeddings=self.prefix_length + self.horizon,
                           use_bidirectional_attention=bidirectional,
                           attn_implementation="sdpa", pad_token_id=None, bos_token_id=None, eos_token_id=None)


def sinusoidal_embedding(t: torch.Tensor, dim: int, *, max_period: float = 10_000.0) -> torch.Tensor:
    """``[B] -> [B, dim]`` sinusoidal features of (scaled) times ``t``."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    args = t.float()[:, None] * freqs[None] * 1000.0
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


class FeatureNormalizer(nn.Module):
    """Per-dimension standardisation of states and motion frames (buffers; fitted once on data).

    With ``relative=True`` a motion frame is represented as its offset from the conditioning state,
    ``m_k - s_t``, standardised per frame index ``k``: the offsets of near frames are small, so unit noise
    (and a model's error) in normalised units is a small motion near the current state instead of one
    as large as the spread of whole poses across the dataset. ``relative=False``: the frames themselves,
    standardised with one mean and std over all frames.
    """

    def __init__(self, dim: int = STATE_DIM, *, horizon: int = 10, relative: bool = False, std_floor: float = 1e-3,
                 frame_noise: bool = False, noise_shrinkage: float = 0.02, context: int = 0):
        super().__init__()
        if context:  # only then: checkpoints without motion context keep their layout
            self.register_buffer("context_mean", torch.zeros(context, dim))
            self.register_buffer("context_std", torch.ones(context, dim))
        self.std_floor, self.relative, self.noise_shrinkage = std_floor, relative, noise_shrinkage
        motion_shape = (horizon, dim) if relative else (dim,)
        if frame_noise:  # only then: checkpoints of white-noise models keep their layout
            self.register_buffer("frame_noise_factor", torch.eye(horizon))
            self.register_buffer("frame_projection", torch.eye(horizon))
        self.register_buffer("state_mean", torch.zeros(dim))
        self.register_buffer("state_std", torch.ones(dim))
        self.register_buffer("motion_mean", torch.zeros(motion_shape))
        self.register_buffer("motion_std", torch.ones(motion_shape))

    @torch.no_grad()
    def fit(self, states: torch.Tensor, motions: torch.Tensor, mask: torch.Tensor | None = None,
            previous: torch.Tensor | None = None) -> None:
        """Fit from states ``[N, 38]`` and motion windows ``[N, H, 38]`` (``mask [N, H]`` marks valid frames)
        and, for a normaliser with context, the frames before each state ``previous [N, K, 38]``."""
        mask = torch.ones(motions.shape[:2], dtype=torch.bool, device=motions.device) if mask is None else mask.bool()
        self.state_mean.copy_(states.mean(0))
        self.state_std.copy_(states.std(0).clamp_min(self.std_floor))
        if hasattr(self, "context_mean"):
            if previous is None:
                raise ValueError("fit: this normaliser has motion context and needs the previous frames")
            offsets = previous - states[:, None]
            self.context_mean.copy_(offsets.mean(0))
            self.context_std.copy_(offsets.std(0).clamp_min(self.std_floor))
        if not self.relative:
            frames = motions[mask]
            self.motion_mean.copy_(frames.mean(0))
            self.motion_std.copy_(frames.std(0).clamp_min(self.std_floor))
            return
        offsets = motions - states[:, None]
        for k in range(offsets.shape[1]):
            valid = offsets[mask[:, k], k]
            if valid.shape[0] < 2:
                raise ValueError(f"fit: frame {k} of the motion windows is valid in {valid.shape[0]} windows")
            self.motion_mean[k] = valid.mean(0)
            self.motion_std[k] = valid.std(0).clamp_min(self.std_floor)

    @torch.no_grad()
    def fit_frame_noise(self, states: torch.Tensor, motions: torch.Tensor, mask: torch.Tensor | None = None, *,
                        rank: int | None = None) -> None:
        """Fit the noise factor ``L [H, H]`` from the correlation ``C`` across frames of the normalised motion
        (full windows, averaged over features): ``L @ w`` with white ``w`` has covariance ``C``.

        ``rank=None``: ``C`` shrunk towards the identity by ``noise_shrinkage`` (Cholesky factor). ``rank=k``:
        exactly the top ``k`` eigen-directions of ``C`` (``L = U_k sqrt(lambda_k)``), and
        ``frame_projection = U_k U_k^T`` projects a velocity onto them (:meth:`project_frames`).
        """
        if not hasattr(self, "frame_noise_factor"):
            raise RuntimeError("fit_frame_noise: this normaliser was built with frame_noise=False")
        if mask is not None:
            complete = mask.bool().all(-1)
            states, motions = states[complete], motions[complete]
        if motions.shape[0] < 2:
            raise ValueError(f"fit_frame_noise: {motions.shape[0]} full motion windows, need at least 2")
        x = self.motion(motions, states)
        x = x - x.mean(0)
        covariance = torch.einsum("nhd,nkd->hk", x, x) / (x.shape[0] * x.shape[2])
        scale = covariance.diagonal().sqrt()
        correlation = covariance / (scale[:, None] * scale[None]).clamp_min(1e-12)
        eye = torch.eye(correlation.shape[0], dtype=correlation.dtype, device=correlation.device)
        if rank is None:
            self.frame_noise_factor.copy_(torch.linalg.cholesky((1 - self.noise_shrinkage) * correlation
                                                                + self.noise_shrinkage * eye))
            self.frame_projection.copy_(eye)
            return
        if not 1 <= rank <= correlation.shape[0]:
            raise ValueError(f"fit_frame_noise: rank must be in [1, {correlation.shape[0]}], got {rank}")
        values, vectors = torch.linalg.eigh(correlation)  # ascending
        top, basis = values[-rank:].clamp_min(0), vectors[:, -rank:]
        factor = torch.zeros_like(correlation)
        factor[:, :rank] = basis * top.sqrt()
        self.frame_noise_factor.copy_(factor)
        self.frame_projection.copy_(basis @ basis.T)

    def frame_noise(self, white: torch.Tensor) -> torch.Tensor:
        """White noise ``[B, H, D]`` -> noise correlated across frames (``L @ white``; identity until fitted)."""
        return torch.einsum("hk,bkd->bhd", self.frame_noise_factor.to(white.dtype), white)

    def project_frames(self, v: torch.Tensor) -> torch.Tensor:
        """``[B, H, D]`` onto the frame subspace of the fitted noise (identity unless fitted with a rank)."""
        return torch.einsum("hk,bkd->bhd", self.frame_projection.to(v.dtype), v)

    def state(self, s: torch.Tensor) -> torch.Tensor:
        return (s - self.state_mean) / self.state_std

    def context(self, previous: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """The frames before the state ``previous [B, K, 38]`` as normalised offsets from ``state [B, 38]``."""
        return (previous - state[:, None] - self.context_mean) / self.context_std

    def motion(self, m: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """Physical frames ``m [B, K, 38]`` (K <= H) given the conditioning state ``[B, 38]`` -> normalised."""
        if self.relative:
            return (m - state[:, None] - self.motion_mean[: m.shape[1]]) / self.motion_std[: m.shape[1]]
        return (m - self.motion_mean) / self.motion_std

    def motion_inverse(self, x: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`motion`: normalised ``x [B, K, 38]`` -> physical frames."""
        if self.relative:
            return x * self.motion_std[: x.shape[1]] + self.motion_mean[: x.shape[1]] + state[:, None]
        return x * self.motion_std + self.motion_mean


class FlowPath:
    """Flow matching's probability path, the one home of its time convention: ``t = 0`` is the data ``m``,
    ``t = 1`` the noise ``eps``, ``x_t = t eps + (1 - t) m``, so ``dx/dt = eps - m``; sampling integrates it
    from ``t = 1`` back to ``t = 0`` (:meth:`euler_step`). Shapes: ``m, eps, x [B, H, F]``, ``t [B]``."""

    @staticmethod
    def interpolate(m: torch.Tensor, eps: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``x_t``: the point of the path at time ``t``."""
        return t[:, None, None] * eps + (1 - t[:, None, None]) * m

    @staticmethod
    def velocity_target(m: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
        """``dx/dt`` along the path (what the velocity field regresses)."""
        return eps - m

    @staticmethod
    def sample_times(steps: int, batch: int, *, device=None, dtype=None) -> list[torch.Tensor]:
        """The ``steps`` times ``[B]`` of a uniform integration from ``t = 1`` towards 0 (step ``1 / steps``)."""
        return [torch.full((batch,), 1.0 - i / steps, device=device, dtype=dtype) for i in range(steps)]

    @staticmethod
    def euler_step(x: torch.Tensor, velocity: torch.Tensor, dt: float) -> torch.Tensor:
        """One step of ``dt`` from ``x_t`` towards the data: ``x_{t - dt}``."""
        return x - dt * velocity


class _GemmaMotionBackbone(nn.Module):
    """Token projections around a GemmaModel; ``tokens -> hidden [B, L, D]``."""

    uses_noise_prior = False  # whether the generator samples from ``config.noise_prior`` (else: white noise)

    def __init__(self, config: MotionGeneratorConfig, *, bidirectional: bool, timed: bool):
        super().__init__()
        self.config = config if self.uses_noise_prior else config.with_white_noise()
        config = self.config
        d = config.hidden_size
        self.normalizer = FeatureNormalizer(config.state_dim, horizon=config.horizon,
                                            relative=config.motion_relative_to_state,
                                            frame_noise=config.noise_prior == "data", context=config.context_frames)
        self.latent_proj = nn.Linear(config.latent_dim, d)
        self.state_proj = nn.Linear(config.state_dim, d)
        self.context_proj = nn.Linear(config.state_dim, d) if config.context_frames else None
        self.motion_proj = nn.Linear(config.state_dim, d)
        self.latent_mlp = (nn.Sequential(nn.Linear(config.latent_dim, d), nn.SiLU(), nn.Linear(d, d))
                           if config.latent_on_motion else None)
        time_dim = config.time_embed_dim
        self.time_mlp = nn.Sequential(nn.Linear(time_dim, d), nn.SiLU(), nn.Linear(d, d)) if timed else None
        self.token_mix = nn.Sequential(nn.Linear(2 * d, d), nn.SiLU(), nn.Linear(d, d)) if timed else None
        self.decoder = GemmaModel(config.gemma(bidirectional=bidirectional))
        self.decoder.embed_tokens.requires_grad_(False)  # unused: the decoder gets inputs_embeds
        self.head = nn.Linear(d, config.state_dim)

    @torch.no_grad()
    def fit_normalizer(self, data) -> None:
        """Standardisation statistics of the states and motion frames of ``data`` (a TensorDict with
        ``"state" [N, 38]``, ``"motion" [N, H, 38]``, optionally ``"motion_mask" [N, H]`` and, with motion
        context, ``"previous" [N, K, 38]``), and for the data noise prior its frame correlation."""
        mask = data.get("motion_mask", None)
        self.normalizer.fit(data["state"], data["motion"], mask, data.get("previous", None))
        if self.config.noise_prior == "data":
            self.normalizer.fit_frame_noise(data["state"], data["motion"], mask, rank=self.config.noise_prior_rank)

    def normalize_motion(self, motion: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """Physical chunks ``[B, H, 38]`` (heading frame of ``state [B, 38]``) -> the normalised frames the
        model works in (the inverse of what sampling returns)."""
        return self.normalizer.motion(motion, state)

    def prefix(self, z: torch.Tensor, state: torch.Tensor, previous: torch.Tensor | None = None) -> torch.Tensor:
        """``[B, prefix_length, D]`` tokens of the latent, the (normalised) state and the context frames."""
        tokens = torch.stack([self.latent_proj(z), self.state_proj(self.normalizer.state(state))], dim=1)
        if self.context_proj is None:
            return tokens
        return torch.cat([tokens, self.context_proj(self.normalizer.context(previous, state))], dim=1)

    def motion_tokens(self, x: torch.Tensor, z: torch.Tensor, t: torch.Tensor | None = None) -> torch.Tensor:
        """``[B, K, D]`` tokens of normalised motion frames ``x [B, K, 38]`` under latent ``z [B, latent_dim]`` (added
        to each with ``latent_on_motion``) at flow or diffusion times ``t [B]`` (timed generators only)."""
        tokens = self.motion_proj(x)
        if self.latent_mlp is not None:
            tokens = tokens + self.latent_mlp(z)[:, None]
        if self.time_mlp is None:
            return tokens
        time = self.time_mlp(sinusoidal_embedding(t, self.config.time_embed_dim))[:, None].expand_as(tokens)
        return self.token_mix(torch.cat([tokens, time], dim=-1))

    def save(self, path: str | Path) -> Path:
        """Weights (incl. normalisation statistics) as safetensors, the config in the metadata."""
        return save_checkpoint(self, path, kind=type(self).__name__, config=asdict(self.config))

    @classmethod
    def load(cls, path: str | Path, *, device: str | torch.device = "cpu"):
        """A generator saved by :meth:`save` (the class must match the file's), in eval mode on ``device``."""
        raw, _ = read_checkpoint_config(path, kind=cls.__name__)
        raw.setdefault("motion_relative_to_state", False)  # files from before the field held absolute frames
        raw.setdefault("noise_prior", "white")  # and those from before the noise prior, white noise
        raw.setdefault("noise_prior_rank", None)
        raw.setdefault("context_frames", 0)  # and those from before motion context, the paper's tokens
        raw.setdefault("frame_stride", 1)  # and those from before strided tokens, consecutive frames
        raw.setdefault("guidance_scale", 1.0)  # and those from before guidance, the conditional model alone
        raw.setdefault("latent_on_motion", False)  # and those from before it, the latent as one token only
        return load_weights(cls(config_from_dict(MotionGeneratorConfig, raw, source=path)), path).to(device).eval()

    def as_module(self, *, in_keys=None, out_keys=("motion_chunk",)) -> TensorDictModule:
        """This generator as a ``TensorDictModule``: ``forward(z_vl, state) -> chunk``, or with motion context
        ``forward(z_vl, state, previous)`` (default in_keys ``("z_vl", "state")`` plus ``"previous"``)."""
        in_keys = in_keys or ("z_vl", "state", "previous")[: 2 + bool(self.config.context_frames)]
        if len(in_keys) != 2 + bool(self.config.context_frames):
            raise ValueError(f"as_module: in_keys {list(in_keys)} must name the latent, the state"
                             + (" and the previous frames" if self.config.context_frames else ""))
        return TensorDictModule(self, in_keys=list(in_keys), out_keys=list(out_keys))

    def chunk(self, tokens: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """The 50 Hz chunk ``[B, chunk_frames, 38]`` of sampled motion ``tokens [B, H, 38]`` after ``state [B, 38]``
        (heading frame): the tokens themselves, or with ``frame_stride > 1`` the frames between them interpolated
        (:func:`~physiflow.modules.chunking.interpolate_tokens`)."""
        return interpolate_tokens(tokens, state, self.config.frame_stride)

    def forward(self, z_vl: torch.Tensor, state: torch.Tensor, previous: torch.Tensor | None = None) -> torch.Tensor:
        """The planner's call: ``z_vl [B, D]``, ``state [B, 38]`` (heading frame) -> the 50 Hz chunk
        ``[B, chunk_frames, 38]`` (:meth:`chunk` of :meth:`sample`)."""
        return self.chunk(self.sample(z_vl, state, previous), state)

    def run(self, embeds: torch.Tensor, **kwargs):
        return self.decoder(inputs_embeds=embeds, **kwargs)

    def encode(self, embeds: torch.Tensor) -> torch.Tensor:
        """Bidirectional pass over ``embeds [B, L, D]`` -> ``[B, L, D]``, calling Gemma's decoder layers
        directly (no mask building: full attention), with rotary embeddings cached per length."""
        length = embeds.shape[1]
        cached = getattr(self, "_rotary", None)
        if cached is None or cached[0] != (length, embeds.device, embeds.dtype):
            positions = torch.arange(length, device=embeds.device)[None]
            cached = ((length, embeds.device, embeds.dtype), positions,
                      self.decoder.rotary_emb(embeds, position_ids=positions))
            self._rotary = cached
        _, positions, rotary = cached
        hidden = embeds
        for layer in self.decoder.layers:
            hidden = layer(hidden, attention_mask=None, position_ids=positions, position_embeddings=rotary)
        return self.decoder.norm(hidden)


def _check_inputs(z: torch.Tensor, state: torch.Tensor, config: MotionGeneratorConfig,
                  previous: torch.Tensor | None = None) -> None:
    if z.dim() != 2 or z.shape[-1] != config.latent_dim:
        raise ValueError(f"z_vl must have shape [B, {config.latent_dim}], got {tuple(z.shape)}")
    if state.shape != (z.shape[0], config.state_dim):
        raise ValueError(f"state must have shape [{z.shape[0]}, {config.state_dim}], got {tuple(state.shape)}")
    expected = (z.shape[0], config.context_frames, config.state_dim)
    if config.context_frames and (previous is None or previous.shape != expected):
        got = None if previous is None else tuple(previous.shape)
        raise ValueError(f"previous must have shape {list(expected)} (the model has motion context), got {got}")
    if not config.context_frames and previous is not None:
        raise ValueError("previous given to a model without motion context (context_frames=0)")


class MotionFlowMatcher(_GemmaMotionBackbone):
    """Conditional flow matching over motion chunks; ``forward(z_vl, state) -> chunk [B, chunk_frames, 38]``.

    As a TensorDict module: ``flow.as_module(in_keys=("z_vl", "state"), out_keys=("motion_chunk",))``.
    """

    uses_noise_prior = True
    path = FlowPath

    def __init__(self, config: MotionGeneratorConfig | None = None):
        super().__init__(config or MotionGeneratorConfig(), bidirectional=True, timed=True)

    def prior_noise(self, white: torch.Tensor) -> torch.Tensor:
        """The noise at t = 1 from a white draw ``[B, H, 38]``: itself (``noise_prior="white"``) or correlated
        across frames (``"data"``)."""
        return self.normalizer.frame_noise(white) if self.config.noise_prior == "data" else white

    def velocity(self, x_t: torch.Tensor, t: torch.Tensor, z: torch.Tensor, state: torch.Tensor,
                 previous: torch.Tensor | None = None) -> torch.Tensor:
        """Velocity field ``[B, H, 38]`` at normalised noisy motion ``x_t [B, H, 38]`` and times ``t [B]``."""
        embeds = torch.cat([self.prefix(z, state, previous), self.motion_tokens(x_t, z, t)], dim=1)
        v = self.head(self.encode(embeds)[:, self.config.prefix_length :])
        return self.normalizer.project_frames(v) if self.config.noise_prior_rank is not None else v

    def guided_velocity(self, x_t: torch.Tensor, t: torch.Tensor, z: torch.Tensor, state: torch.Tensor,
                        previous: torch.Tensor | None = None, *, guidance: float = 1.0) -> torch.Tensor:
        """:meth:`velocity` with classifier-free guidance ``v(0) + guidance * (v(z) - v(0))`` (one batched pass
        over both latents; ``guidance = 1``: :meth:`velocity` itself)."""
        if guidance == 1.0:
            return self.velocity(x_t, t, z, state, previous)
        both = self.velocity(x_t.repeat(2, 1, 1), t.repeat(2), torch.cat([z, torch.zeros_like(z)]),
                             state.repeat(2, 1), None if previous is None else previous.repeat(2, 1, 1))
        conditional, null = both.chunk(2)
        return null + guidance * (conditional - null)

    def sample(self, z: torch.Tensor, state: torch.Tensor, previous: torch.Tensor | None = None, *,
               steps: int | None = None, method: str = "euler", noise: torch.Tensor | None = None,
               generator: torch.Generator | None = None, temperature: float | None = None,
               guidance: float | None = None) -> torch.Tensor:
        """Integrate dx/dt = v from t = 1 (Gaussian noise) to t = 0; returns the chunk in physical units.

        ``guidance`` (default ``config.guidance_scale``): classifier-free guidance (:meth:`guided_velocity`).

        ``noise``: a white draw ``[B, H, 38]`` (drawn when not given), turned into the prior's noise by
        :meth:`prior_noise`. ``temperature`` (default ``config.sample_temperature``) scales the drawn noise
        (not a given ``noise``):
        below 1 the samples move towards the distribution's mode, as in Matcha-TTS's sampling temperature;
        with an under-trained model this trades diversity for smoother chunks. ``previous [B, K, 38]``: the
        frames before ``state`` (models with ``context_frames = K > 0`` only).
        """
        _check_inputs(z, state, self.config, previous)
        if method not in ("euler", "heun"):
            raise ValueError(f"method must be 'euler' or 'heun', got {method!r}")
        temperature = self.config.sample_temperature if temperature is None else temperature
        if temperature < 0:
            raise ValueError(f"temperature must be >= 0, got {temperature}")
        guidance = self.config.guidance_scale if guidance is None else guidance
        if guidance < 0:
            raise ValueError(f"guidance must be >= 0 (1: no guidance), got {guidance}")
        steps = steps or self.config.sample_steps
        shape = (z.shape[0], self.config.horizon, self.config.state_dim)
        if noise is None:
            noise = temperature * torch.randn(shape, generator=generator, device=z.device, dtype=z.dtype)
        x = self.prior_noise(noise)
        dt = 1.0 / steps
        for t in self.path.sample_times(steps, z.shape[0], device=z.device, dtype=z.dtype):
            v = self.guided_velocity(x, t, z, state, previous, guidance=guidance)
            if method == "heun":
                v_next = self.guided_velocity(self.path.euler_step(x, v, dt), t - dt, z, state, previous,
                                              guidance=guidance)
                v = 0.5 * (v + v_next)
            x = self.path.euler_step(x, v, dt)
        return self.normalizer.motion_inverse(x, state)


def cosine_betas(steps: int, *, s: float = 0.008) -> torch.Tensor:
    """The squared-cosine noise schedule (Nichol & Dhariwal), ``[steps]`` betas clipped at 0.999."""
    grid = torch.linspace(0, steps, steps + 1, dtype=torch.float64) / steps
    alpha_bar = torch.cos((grid + s) / (1 + s) * math.pi / 2) ** 2
    return (1 - alpha_bar[1:] / alpha_bar[:-1]).clamp(max=0.999).float()


class MotionDDPM(_GemmaMotionBackbone):
    """DDPM baseline: epsilon prediction on the same backbone; ``forward(z_vl, state)`` samples a chunk.

    It diffuses with white noise as in Ho et al.: its :attr:`config` is the given one with the paper's
    noise (:meth:`MotionGeneratorConfig.with_white_noise`), whatever ``noise_prior`` that one names.

    Both samplers step through the predicted clean chunk ``x0 = (x_k - sqrt(1 - abar_k) eps) / sqrt(abar_k)``,
    clamped to ``[-clip_x0, clip_x0]`` in normalised units (Ho et al.'s ``clip_denoised``): at the noisiest
    step ``1 / sqrt(abar_k)`` reaches ~2000 under the cosine schedule and would amplify any error in eps.
    The ancestral sampler's noise washes that step's error out; deterministic DDIM would carry it to the end,
    so DDIM starts from pure noise at the noisiest step with ``abar_k >= ddim_min_alpha_bar`` (k = 95 of 100:
    there the signal's scale ``sqrt(abar_k)`` is 6 % of the noise's; the schedule's last steps hold less).
    """

    def __init__(self, config: MotionGeneratorConfig | None = None, *, diffusion_steps: int = 100,
                 clip_x0: float | None = 10.0, ddim_min_alpha_bar: float = 3e-3):
        super().__init__(config or MotionGeneratorConfig(), bidirectional=True, timed=True)
        betas = cosine_betas(diffusion_steps)
        self.diffusion_steps, self.clip_x0, self.ddim_min_alpha_bar = diffusion_steps, clip_x0, ddim_min_alpha_bar
        self.register_buffer("betas", betas)
        self.register_buffer("alpha_bar", torch.cumprod(1 - betas, 0))

    def epsilon(self, x_k: torch.Tensor, k: torch.Tensor, z: torch.Tensor, state: torch.Tensor,
                previous: torch.Tensor | None = None) -> torch.Tensor:
        """Predicted noise ``[B, H, 38]`` at step ``k [B]`` (integer, 0 = least noisy)."""
        t = (k.float() + 1) / self.diffusion_steps
        embeds = torch.cat([self.prefix(z, state, previous), self.motion_tokens(x_k, z, t)], dim=1)
        return self.head(self.encode(embeds)[:, self.config.prefix_length :])

    def sample(self, z: torch.Tensor, state: torch.Tensor, previous: torch.Tensor | None = None, *,
               sampler: str = "ddpm", ddim_steps: int = 10, generator: torch.Generator | None = None) -> torch.Tensor:
        """Ancestral DDPM over all steps, or deterministic DDIM over ``ddim_steps``; physical units."""
        _check_inputs(z, state, self.config, previous)
        shape = (z.shape[0], self.config.horizon, self.config.state_dim)
        x = torch.randn(shape, generator=generator, device=z.device, dtype=z.dtype)
        if sampler == "ddpm":
            for k in reversed(range(self.diffusion_steps)):
                x = self._ancestral_step(x, k, z, state, previous, generator)
        elif sampler == "ddim":
            for k, k_prev in self.ddim_schedule(ddim_steps):
                x = self._ddim_step(x, k, k_prev, z, state, previous)
        else:
            raise ValueError(f"sampler must be 'ddpm' or 'ddim', got {sampler!r}")
        return self.normalizer.motion_inverse(x, state)

    def ddim_schedule(self, ddim_steps: int) -> list[tuple[int, int]]:
        """DDIM's ``(k, k_prev)`` pairs: ``ddim_steps`` evenly spaced steps from the noisiest with
        ``alpha_bar >= ddim_min_alpha_bar`` down to 0 (``k_prev = -1``: the clean chunk)."""
        start = int((self.alpha_bar >= self.ddim_min_alpha_bar).nonzero().max())
        ks = torch.linspace(start, 0, ddim_steps).round().long().unique_consecutive().tolist()
        return list(zip(ks, [*ks[1:], -1], strict=True))

    def _denoise(self, x, k: int, z, state, previous) -> tuple[torch.Tensor, torch.Tensor]:
        """``(x0, eps)`` at step ``k``: the clean chunk implied by the predicted noise, clamped, and the noise
        consistent with the clamped chunk (what DDIM steps with)."""
        alpha_bar = self.alpha_bar[k]
        eps = self.epsilon(x, torch.full((z.shape[0],), k, device=z.device), z, state, previous)
        x0 = (x - torch.sqrt(1 - alpha_bar) * eps) / torch.sqrt(alpha_bar)
        if self.clip_x0 is None:
            return x0, eps
        x0 = x0.clamp(-self.clip_x0, self.clip_x0)
        return x0, (x - torch.sqrt(alpha_bar) * x0) / torch.sqrt(1 - alpha_bar)

    def _ancestral_step(self, x, k: int, z, state, previous, generator):
        """A sample of the posterior q(x_{k-1} | x_k, x0) (its mean at k = 0)."""
        x0, _ = self._denoise(x, k, z, state, previous)
        if k == 0:
            return x0
        beta, alpha_bar, prev = self.betas[k], self.alpha_bar[k], self.alpha_bar[k - 1]
        mean = (torch.sqrt(prev) * beta * x0 + torch.sqrt(1 - beta) * (1 - prev) * x) / (1 - alpha_bar)
        variance = beta * (1 - prev) / (1 - alpha_bar)
        noise = torch.randn(x.shape, generator=generator, device=x.device, dtype=x.dtype)
        return mean + torch.sqrt(variance) * noise

    def _ddim_step(self, x, k: int, k_prev: int, z, state, previous):
        prev = self.alpha_bar[k_prev] if k_prev >= 0 else torch.ones((), device=x.device)
        x0, eps = self._denoise(x, k, z, state, previous)
        return torch.sqrt(prev) * x0 + torch.sqrt(1 - prev) * eps


class MotionAutoregressive(_GemmaMotionBackbone):
    """Autoregressive baseline: causal Gemma; frame k is predicted from z, s_t and frames 1..k-1 (no noise:
    its :attr:`config` records white noise, whatever ``noise_prior`` the given one names)."""

    def __init__(self, config: MotionGeneratorConfig | None = None):
        super().__init__(config or MotionGeneratorConfig(), bidirectional=False, timed=False)

    def predict_teacher_forced(self, z: torch.Tensor, state: torch.Tensor, motion: torch.Tensor,
                               previous: torch.Tensor | None = None) -> torch.Tensor:
        """Normalised predictions ``[B, H, 38]`` of every frame from the true previous frames (training)."""
        target = self.normalizer.motion(motion, state)
        embeds = torch.cat([self.prefix(z, state, previous), self.motion_tokens(target[:, :-1], z)], dim=1)
        return self.head(self.run(embeds).last_hidden_state[:, self.config.prefix_length - 1 :])

    @torch.no_grad()
    def sample(self, z: torch.Tensor, state: torch.Tensor, previous: torch.Tensor | None = None) -> torch.Tensor:
        """Generate the chunk frame by frame with a KV cache; physical units."""
        _check_inputs(z, state, self.config, previous)
        cache = DynamicCache(config=self.decoder.config)
        out = self.run(self.prefix(z, state, previous), cache=cache, use_cache=True)
        frame = self.head(out.last_hidden_state[:, -1:])
        frames = [frame]
        for _ in range(self.config.horizon - 1):
            out = self.run(self.motion_tokens(frame, z), cache=out.cache, use_cache=True)
            frame = self.head(out.last_hidden_state[:, -1:])
            frames.append(frame)
        return self.normalizer.motion_inverse(torch.cat(frames, dim=1), state)
