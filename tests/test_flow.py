"""Motion generators: Gemma backbone, flow-matching loss and samplers, baselines, chunking, stage 4."""

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from physiflow.data.motion_chunks import motion_chunk_dataset
from physiflow.envs.tracking import reference_features
from physiflow.losses.flow import AutoregressiveLoss, DDPMLoss, FlowMatchingLoss
from physiflow.losses.physics import PhysicsAwareFinetuneLoss
from physiflow.modules.chunking import heading_to_world, interpolate_tokens, world_to_heading_state
from physiflow.modules.flow import MotionAutoregressive, MotionDDPM, MotionFlowMatcher, MotionGeneratorConfig
from physiflow.modules.hierarchy import rollout_chunks
from physiflow.modules.tracker import MotionTracker, TrackerConfig
from physiflow.motion import synthesize
from physiflow.trainers.flow import train_generator

TINY = MotionGeneratorConfig(hidden_size=32, num_layers=1, num_heads=2, num_kv_heads=1, head_dim=16,
                             intermediate_size=64, time_embed_dim=16)


@pytest.fixture(scope="module")
def data():
    return motion_chunk_dataset([synthesize("turn_left", seed=0), synthesize("raise_arm", seed=0)], stride=3)


def _batch(data, n=8):
    return data[:n]


def test_flow_attention_is_bidirectional_and_ar_is_causal():
    flow, ar = MotionFlowMatcher(TINY), MotionAutoregressive(TINY)
    z, s = torch.randn(1, 256), torch.randn(1, 38)
    x = torch.randn(1, 10, 38, requires_grad=True)
    v = flow.velocity(x, torch.ones(1), z, s)
    (grad,) = torch.autograd.grad(v[0, 0].sum(), x)
    assert grad[0, -1].abs().sum() > 0  # the first motion token sees the last one
    motion = torch.randn(1, 10, 38, requires_grad=True)
    pred = ar.predict_teacher_forced(z, s, motion)
    (grad,) = torch.autograd.grad(pred[0, 3].sum(), motion)
    assert grad[0, 3:].abs().sum() == 0 and grad[0, :3].abs().sum() > 0  # frame 4 sees only frames 1-3


def test_flow_matching_loss_masks_padding_and_samples_beta_times(data):
    torch.manual_seed(0)
    flow = MotionFlowMatcher(TINY)
    flow.fit_normalizer(data)
    loss = FlowMatchingLoss(flow)
    batch = _batch(data).clone()
    batch["motion_mask"][:, 5:] = False
    torch.manual_seed(1)
    a = loss(batch)["loss_flow"]
    batch["motion"][:, 5:] += 1e3  # padded frames must not matter
    torch.manual_seed(1)
    b = loss(batch)["loss_flow"]
    torch.testing.assert_close(a, b)
    t = loss.time_distribution.sample((20000,))
    assert abs(float(t.mean()) - 1.5 / 2.5) < 0.01  # Beta(1.5, 1) has mean 0.6


def test_samplers_integrate_from_noise_to_data():
    flow = MotionFlowMatcher(TINY)
    flow.velocity = lambda x, t, z, s, previous: x  # dx/dt = x integrated from t=1 to t=0
    noise = torch.ones(1, 10, 38)
    z, s = torch.zeros(1, 256), torch.zeros(1, 38)
    euler = flow.sample(z, s, steps=4, noise=noise)
    torch.testing.assert_close(euler, torch.full_like(noise, (1 - 0.25) ** 4))
    heun = flow.sample(z, s, steps=4, method="heun", noise=noise)
    factor = (1 - 0.25 + 0.25**2 / 2) ** 4  # Heun's update for dx/dt = x with step -dt
    torch.testing.assert_close(heun, torch.full_like(noise, factor))
    assert abs(factor - math.exp(-1)) < abs((1 - 0.25) ** 4 - math.exp(-1))  # Heun is the more accurate
    with pytest.raises(ValueError, match="method"):
        flow.sample(z, s, method="rk4")
    with pytest.raises(ValueError, match=r"z_vl must have shape \[B, 256\]"):
        flow.sample(torch.zeros(1, 128), s)


def test_temperature_scales_the_initial_noise():
    flow = MotionFlowMatcher(TINY).eval()
    z, s = torch.randn(2, 256), torch.randn(2, 38)
    with torch.no_grad():
        cooled = flow.sample(z, s, generator=torch.Generator().manual_seed(4), temperature=0.5)
        noise = 0.5 * torch.randn(2, 10, 38, generator=torch.Generator().manual_seed(4))
        torch.testing.assert_close(cooled, flow.sample(z, s, noise=noise))
        modes = [flow.sample(z, s, generator=torch.Generator().manual_seed(k), temperature=0.0) for k in (0, 1)]
    torch.testing.assert_close(modes[0], modes[1])  # temperature 0: the ODE from the mean, no randomness left
    with pytest.raises(ValueError, match="temperature must be >= 0"):
        flow.sample(z, s, temperature=-1.0)


def test_training_reduces_each_loss(data):
    for model, loss_cls in ((MotionFlowMatcher(TINY), FlowMatchingLoss), (MotionDDPM(TINY), DDPMLoss),
                            (MotionAutoregressive(TINY), AutoregressiveLoss)):
        model.fit_normalizer(data)
        curve = train_generator(loss_cls(model), data, steps=120, batch_size=32, lr=2e-3, progress=False)
        assert np.mean(curve[-20:]) < 0.7 * np.mean(curve[:20]), type(model).__name__


def test_ddpm_schedule_and_samplers():
    ddpm = MotionDDPM(TINY)
    assert ddpm.diffusion_steps == 100
    assert torch.all(torch.diff(ddpm.alpha_bar) < 0) and 0 < float(ddpm.alpha_bar[-1]) < 1e-3
    z, s = torch.randn(2, 256), torch.randn(2, 38)
    with torch.no_grad():
        assert ddpm.sample(z, s).shape == (2, 10, 38)
        torch.manual_seed(3)
        a = ddpm.sample(z, s, sampler="ddim", ddim_steps=5)
        torch.manual_seed(3)
        b = ddpm.sample(z, s, sampler="ddim", ddim_steps=5)
    torch.testing.assert_close(a, b)  # DDIM is deterministic given the initial noise
    schedule = ddpm.ddim_schedule(10)
    start = schedule[0][0]  # the noisiest step that still holds signal: past it x0 is ill-conditioned
    assert ddpm.alpha_bar[start] >= ddpm.ddim_min_alpha_bar > ddpm.alpha_bar[start + 1]
    assert len(schedule) == 10 and schedule[-1] == (0, -1)
    assert all(k > k_prev for k, k_prev in schedule)
    assert len(ddpm.ddim_schedule(500)) == start + 1, "no step twice"


def test_ddpm_posterior_step_matches_the_closed_form_and_clamps_x0():
    ddpm = MotionDDPM(TINY, clip_x0=None)
    x, z, s, k = torch.randn(2, 10, 38), torch.randn(2, 256), torch.randn(2, 38), 40
    with torch.no_grad():
        eps = ddpm.epsilon(x, torch.full((2,), k), z, s)
        torch.manual_seed(0)
        ours = ddpm._ancestral_step(x, k, z, s, None, None)
    beta, abar, prev = ddpm.betas[k], ddpm.alpha_bar[k], ddpm.alpha_bar[k - 1]
    mean = (x - beta / torch.sqrt(1 - abar) * eps) / torch.sqrt(1 - beta)  # Ho et al., eq. 11
    torch.manual_seed(0)
    expected = mean + torch.sqrt(beta * (1 - prev) / (1 - abar)) * torch.randn(x.shape)
    torch.testing.assert_close(ours, expected, atol=1e-4, rtol=1e-4)
    clipped = MotionDDPM(TINY, clip_x0=2.0)
    with torch.no_grad():  # untrained: eps is arbitrary, yet the clean chunk stays in range
        for sampler in ("ddpm", "ddim"):
            sample = clipped.normalizer.motion(clipped.sample(z, s, sampler=sampler), s)
            assert sample.abs().max() <= 2.0 + 1e-5, sampler


@pytest.mark.parametrize("latent_on_motion", [False, True])
def test_ar_kv_cache_matches_uncached_generation(latent_on_motion):
    ar = MotionAutoregressive(dataclasses.replace(TINY, latent_on_motion=latent_on_motion)).eval()
    z, s = torch.randn(2, 256), torch.randn(2, 38)
    cached = ar.normalizer.motion(ar.sample(z, s), s)
    with torch.no_grad():
        tokens = ar.prefix(z, s)
        frames = []
        for _ in range(10):
            frame = ar.head(ar.run(tokens).last_hidden_state[:, -1:])
            frames.append(frame)
            tokens = torch.cat([tokens, ar.motion_tokens(frame, z)], dim=1)
    torch.testing.assert_close(cached, torch.cat(frames, dim=1), atol=1e-5, rtol=1e-4)


def test_rollouts_execute_the_first_frames_of_each_chunk_from_the_last_executed_frame_and_fuse_the_overlap():
    def walk_then_stop(calls):
        def generate(z, state_heading):  # first chunk: 0.1 m per frame along x; later chunks: stand still
            chunk = state_heading[:, None].repeat(1, 10, 1)
            if not calls:
                chunk[..., 0] = 0.1 * torch.arange(1, 11, dtype=chunk.dtype)
            calls.append(state_heading)
            return chunk
        return generate

    start, z = torch.zeros(1, 38), torch.zeros(1, 4)
    start[:, 2], start[:, 3], start[:, 7] = 0.75, 1.0, 1.0  # standing, identity 6D rotation
    calls = []
    x = rollout_chunks(walk_then_stop(calls), start, z, chunks=2)[0, :, 0]
    assert len(calls) == 2
    torch.testing.assert_close(x, torch.tensor([0.1, 0.2, 0.3, 0.4, 0.5] + [0.5] * 5))  # planned from x = 0.5
    fused = rollout_chunks(walk_then_stop([]), start, z, chunks=2, fuse=0.5)[0, 5:, 0]
    old = torch.tensor([0.6, 0.7, 0.8, 0.9, 1.0])  # the first chunk's frames not executed
    weight = 0.5 * torch.tensor([1.0, 0.8, 0.6, 0.4, 0.2])  # falling linearly from `fuse` over the overlap
    torch.testing.assert_close(fused, weight * old + (1 - weight) * 0.5)


def test_a_latent_function_is_read_before_every_chunk_from_the_state_it_starts_at():
    def step_toward(z, state_heading):  # each chunk walks z's x metres per frame along the heading
        chunk = state_heading[:, None].repeat(1, 10, 1)
        chunk[..., 0] = z[:, :1] * torch.arange(1, 11, dtype=chunk.dtype)
        return chunk

    start = torch.zeros(1, 38)
    start[:, 2], start[:, 3], start[:, 7] = 0.75, 1.0, 1.0
    seen = []

    def latent_of(state, chunk):  # walk to x = 1, read from where the robot is
        seen.append((chunk, float(state[0, 0])))
        return ((1.0 - state[:, :1]) / 10).expand(-1, 4)

    x = rollout_chunks(step_toward, start, latent_of, chunks=3)[0, :, 0]
    assert [c for c, _ in seen] == [0, 1, 2]
    np.testing.assert_allclose([p for _, p in seen], [0.0, 0.5, 0.75], atol=1e-6)
    torch.testing.assert_close(x[[4, 9, 14]], torch.tensor([0.5, 0.75, 0.875]))
    fixed = rollout_chunks(step_toward, start, torch.full((1, 4), 0.1), chunks=3)
    torch.testing.assert_close(rollout_chunks(step_toward, start, lambda s, c: torch.full((1, 4), 0.1), chunks=3),
                               fixed)
    fused_fixed = rollout_chunks(step_toward, start, torch.full((1, 4), 0.1), chunks=3, fuse=0.5)
    torch.testing.assert_close(rollout_chunks(step_toward, start, lambda s, c: torch.full((1, 4), 0.1), chunks=3,
                                              fuse=0.5), fused_fixed)  # one hierarchy keeps the chunk to blend


def test_oracle_chunks_carry_the_task_oracle_of_each_window_frame():
    from physiflow.motion.tasks import ORACLE_DIM, task_oracle

    motions = [synthesize("navigation_short", seed=1), synthesize("raise_arm", seed=0)]
    oracle = motion_chunk_dataset(motions, stride=7, oracle=True)
    assert oracle["z_vl"].shape == (len(oracle), ORACLE_DIM)
    clip, first = motions[0].clip, oracle["episode"] == 0
    frames = np.arange(0, clip.num_frames - 1, 7)
    expected = task_oracle("navigation_short", motions[0].metadata, clip.root_pos[frames], clip.heading[frames])
    np.testing.assert_allclose(oracle["z_vl"][first].numpy(), expected, atol=1e-6)
    with pytest.raises(ValueError, match="latents"):
        motion_chunk_dataset(motions, oracle=True, latents=torch.zeros(9, 4))


def test_heading_frames_round_trip_and_rollout_shapes(data):
    world = heading_to_world(data["motion"][:4], data["state_world"][:4])
    clip = synthesize("turn_left", seed=0).clip
    np.testing.assert_allclose(world[0].numpy(), clip.state[1:11], atol=1e-5)
    torch.testing.assert_close(world_to_heading_state(data["state_world"][:4]), data["state"][:4], atol=1e-5,
                               rtol=0)
    flow = MotionFlowMatcher(TINY)
    with torch.no_grad():
        frames = rollout_chunks(flow.sample, data["state_world"][:2], data["z_vl"][:2], chunks=3)
    assert frames.shape == (2, 15, 38)


def test_reference_features_match_the_tracking_environment():
    from physiflow.envs import NO_RANDOMIZATION, make_dm_env
    from physiflow.envs.tracking import student_layout

    clip = synthesize("turn_left", seed=0).clip
    env = make_dm_env("tracking", motions=[clip], randomization=NO_RANDOMIZATION, random_start=False)
    timestep = env.reset()
    frame = 60
    for _ in range(frame):
        timestep = env.step(np.zeros(29))
    env_features = timestep.observation["student"][student_layout(env.task.config)["reference"]]
    state = torch.tensor(clip.state_heading[frame - 1 : frame])
    windows, _ = clip.future_windows(1, frame="heading")
    ours = reference_features(state, torch.tensor(windows[frame - 1 : frame]))[0, 0].numpy()
    # one implementation: joints, velocities (backward differences), height and gravity all equal
    np.testing.assert_allclose(ours[:39], env_features[:39], atol=1e-6)
    # the yaw features are relative to the robot in the env, to the conditioning state here
    assert np.allclose(ours[39:], [np.sin(0.0), 1.0], atol=0.2)


@pytest.mark.parametrize("anchor", ["none", "pose"])
def test_stage4_updates_the_flow_model_and_never_the_tracker(data, anchor):
    """Stage 4 through a tracker with or without the anchor error in its input."""
    flow = MotionFlowMatcher(TINY)
    flow.fit_normalizer(data)
    extra = {"none": 0, "pose": 9}[anchor]
    tracker = MotionTracker(TrackerConfig(student_dim=465 + 41 + extra, teacher_dim=8, hidden=(16,),
                                          anchor_observation=anchor))
    batch = _batch(data).clone()
    batch["proprio"] = torch.randn(batch.shape[0], 465)
    loss = PhysicsAwareFinetuneLoss(flow, tracker, sample_steps=2)
    before = {k: v.clone() for k, v in tracker.student_head.state_dict().items()}
    out = loss(batch)
    assert set(out.keys()) == set(loss.out_keys) and set(loss.in_keys) <= set(batch.keys())
    (out["loss_flow"] + out["loss_tracking"]).backward()
    assert all(p.grad is None for p in tracker.student_head.parameters())
    assert flow.head.weight.grad.abs().sum() > 0 and flow.motion_proj.weight.grad.abs().sum() > 0
    train_generator(loss, TensorDict.cat([batch] * 4), steps=3, batch_size=4, progress=False)
    for key, value in tracker.student_head.state_dict().items():
        torch.testing.assert_close(value, before[key], msg=key)


def test_generators_save_load_and_run_as_tensordict_modules(tmp_path, data):
    for cls in (MotionFlowMatcher, MotionDDPM, MotionAutoregressive):
        model = cls(TINY)
        model.fit_normalizer(data)
        loaded = cls.load(model.save(tmp_path / f"{cls.__name__}.safetensors"))
        for (name, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items(), strict=True):
            torch.testing.assert_close(a, b, msg=name)
    with pytest.raises(ValueError, match="not a MotionDDPM"):
        MotionDDPM.load(tmp_path / "MotionFlowMatcher.safetensors")
    module = MotionFlowMatcher(TINY).as_module(out_keys=("chunk",))
    out = module(TensorDict({"z_vl": torch.randn(3, 256), "state": torch.randn(3, 38)}, [3]))
    assert out["chunk"].shape == (3, 10, 38)


@pytest.mark.parametrize("relative", [True, False])
def test_motion_normalisation_round_trips_and_standardises_offsets_per_frame(data, relative):
    from physiflow.modules.flow import FeatureNormalizer

    norm = FeatureNormalizer(horizon=10, relative=relative)
    motion, state, mask = data["motion"], data["state"], data["motion_mask"]
    norm.fit(state, motion, mask)
    x = norm.motion(motion, state)
    torch.testing.assert_close(norm.motion_inverse(x, state), motion, atol=1e-4, rtol=1e-4)
    if relative:  # each frame index: zero mean, unit std of the offsets from s_t (where the frame is valid)
        for k in range(10):
            valid = x[mask[:, k], k]
            torch.testing.assert_close(valid.mean(0), torch.zeros(38), atol=1e-3, rtol=0)
            spread = valid.std(0)[norm.motion_std[k] > norm.std_floor]
            torch.testing.assert_close(spread, torch.ones_like(spread), atol=1e-3, rtol=0)
        assert (norm.motion_std[0] <= norm.motion_std[-1] + 1e-6).all(), "near frames have the smaller spread"
        assert norm.motion_std[0, 9:].mean() < 0.2 * norm.motion_std[-1, 9:].mean()
    with pytest.raises(ValueError, match="frame 9"):
        FeatureNormalizer(relative=True).fit(state[:5], motion[:5], torch.arange(10)[None].expand(5, 10) < 9)


def test_generator_checkpoints_from_before_relative_motion_and_noise_prior_load_as_they_were_trained(tmp_path, data):
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    old = MotionGeneratorConfig(**{**TINY.with_white_noise().__dict__, "motion_relative_to_state": False})
    path = MotionFlowMatcher(old).save(tmp_path / "old.safetensors")
    with safe_open(str(path), framework="pt") as f:
        metadata = f.metadata()
    config = json.loads(metadata["config"])
    for field in ("motion_relative_to_state", "noise_prior", "noise_prior_rank"):
        del config[field]
    save_file(load_file(str(path)), str(path), metadata={**metadata, "config": json.dumps(config)})
    loaded = MotionFlowMatcher.load(path)
    assert not loaded.config.motion_relative_to_state and loaded.normalizer.motion_mean.shape == (38,)
    assert loaded.config.noise_prior == "white" and not hasattr(loaded.normalizer, "frame_noise_factor")


def test_data_noise_prior_is_correlated_across_frames_and_drives_the_sampler(data, tmp_path):
    config = MotionGeneratorConfig(**{**TINY.__dict__, "noise_prior": "data", "noise_prior_rank": None})
    flow = MotionFlowMatcher(config).eval()
    flow.fit_normalizer(data)
    factor = flow.normalizer.frame_noise_factor
    correlation = factor @ factor.T
    torch.testing.assert_close(correlation.diagonal(), torch.ones(10), atol=1e-5, rtol=0)
    assert correlation[0, 1] > 0.9, "neighbouring frames of smooth motion are strongly correlated"
    white = torch.randn(4000, 10, 38)
    colored = flow.prior_noise(white)
    empirical = torch.einsum("nhd,nkd->hk", colored, colored) / (4000 * 38)
    torch.testing.assert_close(empirical, correlation, atol=0.02, rtol=0)
    z, s = data["z_vl"][:2], data["state"][:2]
    w = torch.randn(2, 10, 38)
    with torch.no_grad():
        x1 = flow.normalizer.frame_noise(w)
        expected = flow.normalizer.motion_inverse(x1 - flow.velocity(x1, torch.ones(2), z, s), s)
        torch.testing.assert_close(flow.sample(z, s, steps=1, noise=w), expected)
    loaded = MotionFlowMatcher.load(flow.save(tmp_path / "prior.safetensors"))
    torch.testing.assert_close(loaded.normalizer.frame_noise_factor, factor)
    white = MotionFlowMatcher(TINY.with_white_noise())
    assert not hasattr(white.normalizer, "frame_noise_factor"), "white: no extra buffer"
    with pytest.raises(ValueError, match="noise_prior"):
        MotionGeneratorConfig(noise_prior="pink")
    for baseline in (MotionDDPM(config), MotionAutoregressive(config)):  # they diffuse / decode without noise prior
        assert baseline.config.noise_prior == "white" and baseline.config.noise_prior_rank is None
        assert not hasattr(baseline.normalizer, "frame_noise_factor")
        assert baseline.config.hidden_size == config.hidden_size


def test_low_rank_noise_prior_keeps_flow_and_samples_in_the_top_frame_components(data):
    config = MotionGeneratorConfig(**{**TINY.__dict__, "noise_prior": "data", "noise_prior_rank": 3})
    flow = MotionFlowMatcher(config).eval()
    flow.fit_normalizer(data)
    projection = flow.normalizer.frame_projection
    torch.testing.assert_close(projection @ projection, projection, atol=1e-5, rtol=0)
    assert abs(float(projection.trace()) - 3) < 1e-4
    z, s = data["z_vl"][:3], data["state"][:3]
    with torch.no_grad():
        x = flow.normalizer.motion(flow.sample(z, s), s)
    outside = x - flow.normalizer.project_frames(x)
    assert outside.abs().max() < 1e-4, "no motion outside the kept frame components"
    loss = FlowMatchingLoss(flow)(data[:8])
    assert torch.isfinite(loss["loss_flow"])
    with pytest.raises(ValueError, match="noise_prior_rank needs"):
        MotionGeneratorConfig(noise_prior="white", noise_prior_rank=3)
    with pytest.raises(ValueError, match="noise_prior_rank must be in"):
        MotionGeneratorConfig(horizon=3, noise_prior_rank=4)


@pytest.mark.parametrize("loss_class, model_class", [(FlowMatchingLoss, MotionFlowMatcher), (DDPMLoss, MotionDDPM),
                                                     (AutoregressiveLoss, MotionAutoregressive)])
@pytest.mark.parametrize("context", [0, 1])
def test_losses_read_only_the_keys_set_with_set_keys(data, loss_class, model_class, context):
    """TorchRL's test of ``set_keys``: every accepted key renamed, a tensordict holding only the renamed keys
    (``previous`` is read only by a model with motion context)."""
    model = model_class(dataclasses.replace(TINY, context_frames=context))
    model.fit_normalizer(data)
    loss = loss_class(model)
    fields = [name for name in vars(loss.default_keys()) if context or name != "previous"]
    loss.set_keys(**{name: f"renamed_{name}" for name in fields})
    batch = data[:4]
    renamed = TensorDict({f"renamed_{name}": batch[name] for name in fields}, batch_size=[4])
    assert set(loss.in_keys) == set(renamed.keys())
    torch.manual_seed(0)
    out = loss(renamed)
    assert set(out.keys()) == set(loss.out_keys)
    torch.manual_seed(0)
    expected = loss_class(model)(batch.select(*fields))
    for key in out.keys():
        if key.startswith("loss_"):
            torch.testing.assert_close(out[key], expected[key])


def test_state_noise_perturbs_the_state_and_returns_to_the_true_motion_by_the_last_frame(data):
    from physiflow.losses.flow import StateNoise, perturb_state
    from physiflow.robot.conventions import quat_yaw, rot6d_to_quat

    state, motion = data["state"][:16], data["motion"][:16]
    same_state, same_motion, none = perturb_state(state, motion, StateNoise())
    assert none is None
    torch.testing.assert_close(same_state, state)
    torch.testing.assert_close(same_motion, motion)
    noisy_state, noisy_motion, _ = perturb_state(state, motion, StateNoise(joints=0.1, height=0.02, tilt=0.05),
                                              generator=torch.Generator().manual_seed(0))
    offset = noisy_state[:, 9:] - state[:, 9:]
    assert 0.05 < float(offset.std()) < 0.15  # the joints moved by about the given std
    torch.testing.assert_close(noisy_state[:, :2], state[:, :2])  # xy and heading are left alone
    torch.testing.assert_close(quat_yaw(rot6d_to_quat(noisy_state[:, 3:9])), quat_yaw(rot6d_to_quat(state[:, 3:9])),
                               atol=1e-5, rtol=0)
    assert float((noisy_state[:, 2] - state[:, 2]).abs().max()) > 0
    torch.testing.assert_close(noisy_motion[:, -1], motion[:, -1], atol=0.02, rtol=0)  # back on the motion by frame H
    # (up to the heading turn a tilt makes at second order)
    first = noisy_motion[:, 0, 9:] - motion[:, 0, 9:]
    torch.testing.assert_close(first, offset * (1 - 1 / motion.shape[1]), atol=1e-5, rtol=0)  # the offset decays
    previous = data["previous"][:16]
    moved_state, _, moved_previous = perturb_state(state, motion, StateNoise(joints=0.1, height=0.02),
                                                   previous=previous, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(moved_previous[..., 2:] - moved_state[:, None, 2:], previous[..., 2:]
                               - state[:, None, 2:], atol=1e-5, rtol=0)  # the frame before moves with the state
    from physiflow.losses.flow import perturbed_samples

    copy = perturbed_samples(data[:16], StateNoise(joints=0.1), seed=3)
    assert not torch.equal(copy["state"], state) and torch.equal(data["state"][:16], state)  # a copy, perturbed
    torch.testing.assert_close(copy["z_vl"], data["z_vl"][:16])
    with pytest.raises(ValueError, match=r"StateNoise\.joints"):
        StateNoise(joints=-0.1)
    with pytest.raises(ValueError, match=r"StateNoise\.fraction"):
        StateNoise(fraction=1.5)


def _record_velocity_input(flow, name: str) -> list:
    """Wrap ``flow.velocity`` so that each call appends a copy of its input ``name`` to the returned list."""
    seen, original = [], flow.velocity

    def recording(x, t, z, state, previous):
        seen.append({"state": state, "previous": previous}[name].clone())
        return original(x, t, z, state, previous)

    flow.velocity = recording
    return seen


def test_flow_matching_loss_trains_on_perturbed_states_only_in_training_mode(data):
    from physiflow.losses.flow import StateNoise

    flow = MotionFlowMatcher(TINY)
    flow.fit_normalizer(data)
    loss = FlowMatchingLoss(flow, state_noise=StateNoise(joints=0.3))
    seen = _record_velocity_input(flow, "state")
    batch = _batch(data)
    loss(batch)
    loss.eval()
    loss(batch)
    assert not torch.allclose(seen[0], batch["state"]) and torch.equal(seen[1], batch["state"])


def test_a_motion_context_flow_reads_the_frame_before_its_state_and_keeps_it_through_a_checkpoint(data, tmp_path):
    flow = MotionFlowMatcher(dataclasses.replace(TINY, context_frames=1))
    flow.fit_normalizer(data)
    z, state, previous = data["z_vl"][:4], data["state"][:4], data["previous"][:4]
    torch.manual_seed(0)
    chunk = flow.sample(z, state, previous)
    assert chunk.shape == (4, 10, 38)
    torch.manual_seed(0)
    assert not torch.allclose(flow.sample(z, state, previous + 0.05), chunk)  # the velocity is an input
    loaded = MotionFlowMatcher.load(flow.save(tmp_path / "flow.safetensors"))
    assert loaded.config.context_frames == 1
    torch.manual_seed(0)
    torch.testing.assert_close(loaded.sample(z, state, previous), chunk)
    assert torch.isfinite(FlowMatchingLoss(flow)(data[:8])["loss_flow"])
    with pytest.raises(ValueError, match=r"previous must have shape \[4, 1, 38\]"):
        flow.sample(z, state)
    with pytest.raises(ValueError, match="previous given to a model without motion context"):
        MotionFlowMatcher(TINY).sample(z, state, previous)
    with pytest.raises(ValueError, match="context_frames must be 0 or 1"):
        MotionGeneratorConfig(context_frames=2)
    with pytest.raises(ValueError, match="needs the previous frames"):
        MotionFlowMatcher(dataclasses.replace(TINY, context_frames=1)).fit_normalizer(data.exclude("previous"))


def test_context_dropout_puts_the_frame_before_at_the_state_in_training_only(data):
    flow = MotionFlowMatcher(dataclasses.replace(TINY, context_frames=1))
    flow.fit_normalizer(data)
    loss = FlowMatchingLoss(flow, context_dropout=1.0)
    seen = _record_velocity_input(flow, "previous")
    batch = _batch(data)
    loss(batch)
    loss.eval()
    loss(batch)
    torch.testing.assert_close(seen[0], batch["state"][:, None])  # at rest: the state itself
    torch.testing.assert_close(seen[1], batch["previous"])  # evaluation sees the true frame
    with pytest.raises(ValueError, match="context_dropout needs a model with motion context"):
        FlowMatchingLoss(MotionFlowMatcher(TINY), context_dropout=0.5)
    with pytest.raises(ValueError, match=r"context_dropout must be in \[0, 1\]"):
        FlowMatchingLoss(flow, context_dropout=1.5)


def test_a_strided_flow_plans_a_longer_chunk_from_as_many_tokens_and_fills_in_the_frames_between(data, tmp_path):
    motions = [synthesize("turn_left", seed=0), synthesize("raise_arm", seed=0)]
    strided = motion_chunk_dataset(motions, stride=3, frame_stride=5)
    windows, valid = motions[0].clip.future_windows(50, frame="heading")  # the tokens: frames 5, 10, ..., 50 ahead
    first = strided[strided["episode"] == 0]
    np.testing.assert_array_equal(first["motion_mask"].numpy(), valid[::3][: len(first)][:, 4::5])
    np.testing.assert_allclose(first["motion"].numpy(), windows[::3][: len(first)][:, 4::5], atol=1e-5)
    config = dataclasses.replace(TINY, frame_stride=5)
    assert config.chunk_frames == 50
    flow = MotionFlowMatcher(config)
    flow.fit_normalizer(strided)
    z, state = strided["z_vl"][:4], strided["state"][:4]
    torch.manual_seed(0)
    tokens = flow.sample(z, state)
    torch.manual_seed(0)
    chunk = flow(z, state)  # what the planner executes: the 50 Hz chunk
    assert tokens.shape == (4, 10, 38) and chunk.shape == (4, 50, 38)
    torch.testing.assert_close(chunk[:, 4::5], interpolate_tokens(tokens, state, 5)[:, 4::5])
    torch.testing.assert_close(chunk[:, 4::5, 9:], tokens[:, :, 9:])  # the tokens are its every fifth frame
    torch.testing.assert_close(chunk[:, 1, 9:], state[:, 9:] + 0.4 * (tokens[:, 0, 9:] - state[:, 9:]))  # between
    halves = chunk[..., 3:9].reshape(4, 50, 2, 3)
    torch.testing.assert_close(halves.norm(dim=-1), torch.ones(4, 50, 2))  # rotations stay orthonormal
    assert torch.isfinite(FlowMatchingLoss(flow)(strided[:8])["loss_flow"])
    loaded = MotionFlowMatcher.load(flow.save(tmp_path / "strided.safetensors"))
    assert loaded.config.frame_stride == 5
    torch.manual_seed(0)
    torch.testing.assert_close(loaded(z, state), chunk)
    assert interpolate_tokens(tokens, state, 1) is tokens
    with pytest.raises(ValueError, match="frame_stride must be >= 1"):
        MotionGeneratorConfig(frame_stride=0)
    tracker = MotionTracker(TrackerConfig(student_dim=465 + 41, teacher_dim=8, hidden=(16,), anchor_observation="none"))
    with pytest.raises(ValueError, match=r"flow: stage 4 needs consecutive motion frames \(frame_stride=1\)"):
        PhysicsAwareFinetuneLoss(flow, tracker)


def _latent_spy(data):
    """A fitted tiny flow whose velocity calls record the latents they get: ``(flow, seen)``; ``del
    flow.velocity`` restores the method."""
    flow = MotionFlowMatcher(TINY)
    flow.fit_normalizer(data)
    seen = []
    velocity = flow.velocity

    def spy(x_t, t, z, state, previous=None):
        seen.append(z.clone())
        return velocity(x_t, t, z, state, previous)

    flow.velocity = spy
    return flow, seen


def test_latent_dropout_trains_on_the_null_latent_and_guidance_extrapolates_from_it(data, tmp_path):
    flow, seen = _latent_spy(data)
    loss = FlowMatchingLoss(flow, latent_dropout=1.0)
    loss(_batch(data))
    assert (seen[-1] == 0).all()  # training: every latent dropped
    loss.eval()
    loss(_batch(data))
    torch.testing.assert_close(seen[-1], _batch(data)["z_vl"])  # evaluation: the latents as given
    del flow.velocity
    batch = _batch(data, 4)
    x, t = torch.randn(4, TINY.horizon, 38), torch.full((4,), 0.5)
    with torch.no_grad():
        conditional = flow.velocity(x, t, batch["z_vl"], batch["state"])
        null = flow.velocity(x, t, torch.zeros_like(batch["z_vl"]), batch["state"])
        guided = flow.guided_velocity(x, t, batch["z_vl"], batch["state"], guidance=3.0)
        torch.testing.assert_close(guided, null + 3.0 * (conditional - null), atol=1e-5, rtol=1e-4)
        noise = torch.randn(4, TINY.horizon, 38)
        unguided = flow.sample(batch["z_vl"], batch["state"], noise=noise, guidance=0.0)
        torch.testing.assert_close(unguided, flow.sample(torch.zeros_like(batch["z_vl"]), batch["state"], noise=noise),
                                   atol=1e-5, rtol=1e-4)
    guided_config = dataclasses.replace(TINY, guidance_scale=2.5)
    saved = MotionFlowMatcher(guided_config)
    saved.fit_normalizer(data)
    assert MotionFlowMatcher.load(saved.save(tmp_path / "guided.safetensors")).config.guidance_scale == 2.5
    with pytest.raises(ValueError, match="guidance_scale"):
        dataclasses.replace(TINY, guidance_scale=-1.0)
    with pytest.raises(ValueError, match="latent_dropout"):
        FlowMatchingLoss(flow, latent_dropout=1.5)


@pytest.mark.parametrize("cls", [MotionFlowMatcher, MotionDDPM, MotionAutoregressive])
def test_latent_on_motion_adds_the_latent_to_every_motion_token_and_keeps_it_through_a_checkpoint(cls, data,
                                                                                                 tmp_path):
    model = cls(dataclasses.replace(TINY, latent_on_motion=True)).eval()
    model.fit_normalizer(data)
    x, z = torch.randn(3, TINY.horizon, 38), torch.randn(3, TINY.latent_dim)
    t = torch.full((3,), 0.5) if model.time_mlp is not None else None
    with torch.no_grad():
        tokens, other = model.motion_tokens(x, z, t), model.motion_tokens(x, z.flip(0), t)
        plain = model.motion_proj(x) + model.latent_mlp(z)[:, None]
    assert not torch.allclose(tokens, other)  # every motion token reads the latent, not only the latent's token
    if t is None:
        torch.testing.assert_close(tokens, plain)
    loaded = cls.load(model.save(tmp_path / "lom.safetensors"))
    assert loaded.config.latent_on_motion and loaded.latent_mlp is not None
    torch.testing.assert_close(loaded.motion_tokens(x, z, t), tokens)
    paper = cls(TINY)  # the paper's conditioning: motion tokens that do not read the latent themselves
    assert paper.latent_mlp is None
    torch.testing.assert_close(paper.motion_tokens(x, z, t), paper.motion_tokens(x, z.flip(0), t))


def test_latent_noise_perturbs_the_training_latents_only(data):
    """``latent_noise``: Gaussian noise of that std on every latent in training, none in evaluation; negative
    values are refused by name."""
    flow, seen = _latent_spy(data)
    loss = FlowMatchingLoss(flow, latent_noise=0.5)
    batch = _batch(data, 64)
    loss(batch)
    offset = seen[-1] - batch["z_vl"]
    assert abs(float(offset.std()) - 0.5) < 0.05 and abs(float(offset.mean())) < 0.05
    loss.eval()
    loss(batch)
    torch.testing.assert_close(seen[-1], batch["z_vl"])
    with pytest.raises(ValueError, match="latent_noise"):
        FlowMatchingLoss(flow, latent_noise=-0.1)
