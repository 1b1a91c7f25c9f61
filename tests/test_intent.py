"""Intent CVAE on tiny SigLIP towers: paths, LoRA, loading, curriculum loss, bad input."""

import pytest
import torch
from tensordict import TensorDict

from physiflow.losses.intent import CurriculumWeights, CVAECurriculumLoss
from physiflow.modules.intent import GradientReversal, IntentCVAE, IntentCVAEConfig, preprocess_images

TINY_VISION = {"hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 1, "num_attention_heads": 2,
               "patch_size": 16}
TINY_TEXT = {"hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 1, "num_attention_heads": 2,
             "vocab_size": 64, "max_position_embeddings": 16}


def _config(**kw):
    kw = {"image_size": 32, "vision_config": TINY_VISION, **kw}
    return IntentCVAEConfig(latent_dim=16, fusion_dim=32, fusion_layers=1, fusion_heads=2, text_config=TINY_TEXT, **kw)


def _batch(n=4, images=True):
    gen = torch.Generator().manual_seed(0)
    data = {"input_ids": torch.randint(1, 64, (n, 8), generator=gen),
            "attention_mask": torch.ones(n, 8, dtype=torch.long),
            "motion_increments": torch.randn(n, 10, 38, generator=gen), "task_id": torch.arange(n) % 9,
            "has_images": torch.tensor([True, True, False, True][:n])}
    if images:
        pixels = torch.randint(0, 256, (n, 32, 32, 3), dtype=torch.uint8, generator=gen)
        data["pixels"] = {"ego": preprocess_images(pixels, size=32), "exo": preprocess_images(pixels.flip(1), size=32)}
    return TensorDict(data, [n])


def test_training_and_inference_paths_have_the_residual_posterior():
    model = IntentCVAE(_config())
    td = _batch()
    out = model(td["pixels", "ego"], td["pixels", "exo"], td["input_ids"], td["attention_mask"],
                td["motion_increments"], td["has_images"])
    assert out["z"].shape == (4, 16) and out["recon"].shape == (4, 10, 38)
    feature, _ = model.encode(td["pixels", "ego"], td["pixels", "exo"], td["input_ids"], td["attention_mask"],
                              td["has_images"])
    mu_prior, _ = model.prior(feature)
    mu_e, _ = model._gaussian(model.posterior_head(torch.cat([feature, td["motion_increments"].flatten(1)], -1)))
    torch.testing.assert_close(out["mu_post"], mu_prior + mu_e)
    z = model.infer(td["pixels", "ego"], td["pixels", "exo"], td["input_ids"], td["attention_mask"])
    torch.testing.assert_close(z, model.infer(td["pixels", "ego"], td["pixels", "exo"], td["input_ids"],
                                              td["attention_mask"]))  # the prior mean: deterministic


def test_lora_trains_adapters_only_and_can_be_switched_off():
    with_lora = IntentCVAE(_config())
    trainable = [n for n, p in with_lora.vision.named_parameters() if p.requires_grad]
    assert trainable and all("lora" in n for n in trainable)
    without = IntentCVAE(_config(use_lora=False))
    assert not any(p.requires_grad for p in without.vision.parameters())
    assert not any(p.requires_grad for p in without.text.parameters())


def test_towers_load_from_a_local_pretrained_directory(tmp_path):
    """The real loading path (``from_pretrained`` on a SigLIP checkpoint) on a tiny checkpoint saved here."""
    from transformers import SiglipConfig, SiglipModel

    full = SiglipModel(SiglipConfig(vision_config={**TINY_VISION, "image_size": 32}, text_config=TINY_TEXT))
    full.save_pretrained(tmp_path / "siglip")
    model = IntentCVAE(_config(), pretrained=tmp_path / "siglip")
    ours = dict(model.vision.named_parameters())
    key = next(k for k in ours if k.endswith("patch_embedding.weight"))
    torch.testing.assert_close(ours[key], full.vision_model.embeddings.patch_embedding.weight)
    text = dict(model.text.named_parameters())
    key = next(k for k in text if k.endswith("token_embedding.weight"))
    torch.testing.assert_close(text[key], full.text_model.embeddings.token_embedding.weight)
    model.vision.save_pretrained(tmp_path / "adapters")  # LoRA adapters in peft's own format
    assert (tmp_path / "adapters" / "adapter_config.json").is_file()


def test_curriculum_phases_and_ablation_switches():
    model = IntentCVAE(_config())
    weights = CurriculumWeights(phase1_steps=2, warmup_steps=2)
    loss = CVAECurriculumLoss(model, weights)
    out = loss(_batch())
    assert int(out["phase"]) == 1 and float(out["weight_pc"]) == 0 and float(out["weight_vl"]) == 0
    assert {"loss_recon", "loss_kl", "loss_pc", "loss_vl", "loss_aux", "loss_disc", "loss_goal"} <= set(out.keys())
    sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    for _ in range(3):
        loss.step_schedule()
    out = loss(_batch())
    assert int(out["phase"]) == 2 and float(out["weight_pc"]) == pytest.approx(1.0)
    ablated = CVAECurriculumLoss(model, CurriculumWeights(use_pc=False, use_disc=False, use_vl=False, curriculum=False))
    out = ablated(_batch())
    assert float(out["weight_pc"]) == float(out["weight_disc"]) == float(out["weight_vl"]) == 0
    assert float(out["weight_aux"]) == 1.0  # curriculum off: every other term on from the first step
    flat = ablated.time_weights(10, "cpu")
    torch.testing.assert_close(flat, torch.full((10,), 0.1))


def test_language_only_samples_and_gradient_reversal():
    model = IntentCVAE(_config())
    td = _batch(images=False)
    out = model(None, None, td["input_ids"], td["attention_mask"], td["motion_increments"],
                torch.zeros(4, dtype=torch.bool))
    assert torch.isfinite(out["z"]).all()
    x = torch.ones(3, requires_grad=True)
    GradientReversal.apply(x, 0.5).sum().backward()
    torch.testing.assert_close(x.grad, torch.full((3,), -0.5))


def test_bad_images_are_named():
    with pytest.raises(ValueError, match=r"\('pixels', 'ego'\): expected uint8 images"):
        preprocess_images(torch.zeros(2, 32, 32, 3), size=32, key="('pixels', 'ego')")
    with pytest.raises(ValueError, match="exo: expected uint8 images"):
        preprocess_images(torch.zeros(2, 3, 32, 32, dtype=torch.uint8), size=32, key="exo")
    with pytest.raises(ValueError, match="ego: views of 48x32 pixels; this model was trained on 32x32"):
        preprocess_images(torch.zeros(2, 48, 32, 3, dtype=torch.uint8), size=32, key="ego")


def test_table1_metrics_are_defined_and_bounded():
    from physiflow.eval.intent_metrics import intent_metrics

    model = IntentCVAE(_config())
    td = _batch(n=4)
    batch = td.select(("pixels", "ego"), ("pixels", "exo"), "input_ids", "attention_mask", "motion_increments").update(
        {"task_id": torch.tensor([0, 1, 0, 1]), "episode": torch.tensor([0, 1, 2, 3])})
    metrics = intent_metrics(model, batch)
    assert set(metrics) == {"recon_post", "recon_prior", "future_shuffle_gap", "kl", "retrieval_cross_episode",
                            "retrieval_same_task", "retrieval_top1", "text_use_gap_zero", "z_use_gap"}
    for name in ("retrieval_cross_episode", "retrieval_same_task", "retrieval_top1"):
        assert 0.0 <= metrics[name] <= 1.0
    assert metrics["recon_post"] > 0 and metrics["kl"] >= 0
    zeroed = IntentCVAE(_config(text_scale=0.0))
    assert intent_metrics(zeroed, batch)["text_use_gap_zero"] == 0.0  # text scale 0: the decoder ignores text


def test_word_tokenizer_covers_the_instructions():
    from physiflow.modules.tokenizer import UNK, WordTokenizer
    from physiflow.motion import TASKS, synthesize

    tokenizer = WordTokenizer()
    texts = [synthesize(task, seed=0).instruction for task in TASKS]
    out = tokenizer(texts)
    assert not (out["input_ids"] == UNK).any() and out["attention_mask"].sum(1).min() > 0
    with pytest.raises(ValueError, match="instruction: empty text at batch positions \\[1\\]"):
        tokenizer(["stand up", "  "])


def test_checkpoint_round_trip_and_inference_module(tmp_path):
    from physiflow.modules.tokenizer import WordTokenizer

    tokenizer = WordTokenizer()
    text = {**TINY_TEXT, "vocab_size": tokenizer.vocab_size}
    model = IntentCVAE(IntentCVAEConfig(latent_dim=16, fusion_dim=32, fusion_layers=1, fusion_heads=2, image_size=32,
                                        vision_config=TINY_VISION, text_config=text)).eval()
    with torch.no_grad():  # make the heads non-trivial so a lost weight would show
        for p in model.parameters():
            p.add_(0.01 * torch.randn_like(p))
    loaded = IntentCVAE.load(model.save(tmp_path / "cvae.safetensors"))
    pixels = torch.randint(0, 256, (2, 32, 32, 3), dtype=torch.uint8)
    td = TensorDict({"pixels": {"ego": pixels, "exo": pixels.flip(1)}}, [2])
    td["instruction"] = ["turn left", "raise your right arm"]
    module = model.inference_module(tokenizer=tokenizer)
    larger = td.clone().set(("pixels", "ego"), torch.zeros(2, 40, 40, 3, dtype=torch.uint8))
    with pytest.raises(ValueError, match=r"pixels/ego: views of 40x40 pixels; this model was trained on 32x32"):
        module(larger)
    with torch.no_grad():
        z = module(td.clone())["z_vl"]
        z_loaded = loaded.inference_module(tokenizer=tokenizer)(td.clone())["z_vl"]
    assert z.shape == (2, 16)
    torch.testing.assert_close(z, z_loaded)
    assert not torch.allclose(z[0], z[1])  # the instruction matters
    with pytest.raises(ValueError, match="not a IntentCVAE checkpoint"):
        from safetensors.torch import save_file

        save_file({"x": torch.zeros(1)}, str(tmp_path / "other.safetensors"))
        IntentCVAE.load(tmp_path / "other.safetensors")


def test_motion_statistics_standardise_and_round_trip():
    model = IntentCVAE(_config())
    gen = torch.Generator().manual_seed(1)
    motion = torch.randn(50, 10, 38, generator=gen) * torch.linspace(1e-3, 1.0, 38) + 0.5
    motion[..., 5] = 0.0  # a feature that never moves: floored, not divided by zero
    mask = torch.ones(50, 10, dtype=torch.bool)
    mask[:, -2:] = False
    model.fit_motion_statistics(motion, mask)
    standard = model.standardize(motion[mask])
    torch.testing.assert_close(standard.mean(0)[torch.arange(38) != 5], torch.zeros(37), atol=1e-5, rtol=0)
    torch.testing.assert_close(standard.std(0)[torch.arange(38) != 5], torch.ones(37), atol=1e-5, rtol=0)
    assert float(model.motion_std[5]) == pytest.approx(model.config.motion_std_floor)
    torch.testing.assert_close(model.destandardize(model.standardize(motion)), motion)
    with pytest.raises(ValueError, match=r"motion: expected \[N, H, 38\]"):
        model.fit_motion_statistics(motion[..., :10])


def test_statistics_travel_with_the_checkpoint(tmp_path):
    model = IntentCVAE(_config())
    model.fit_motion_statistics(torch.randn(20, 10, 38) * 3.0)
    model.save(tmp_path / "cvae.safetensors")
    loaded = IntentCVAE.load(tmp_path / "cvae.safetensors")
    torch.testing.assert_close(loaded.motion_std, model.motion_std)
    torch.testing.assert_close(loaded.motion_mean, model.motion_mean)


def test_free_bits_floor_each_latent_dimension():
    model = IntentCVAE(_config())
    td = _batch()
    torch.manual_seed(0)
    plain = CVAECurriculumLoss(model, CurriculumWeights(beta=1.0))(td)
    torch.manual_seed(0)
    floored = CVAECurriculumLoss(model, CurriculumWeights(beta=1.0, free_bits=100.0))(td)
    torch.testing.assert_close(floored["raw_kl"], plain["raw_kl"])  # the metric is the true KL
    # every dimension below the floor: the cost is the floor times the latent size
    assert float(floored["loss_kl"].detach()) == pytest.approx(100.0 * model.config.latent_dim)


def test_goal_regression_uses_samples_with_images_and_a_goal():
    model = IntentCVAE(_config())
    td = _batch()
    td["goal"] = torch.tensor([[1.0, 0.0], [2.0, 1.0], [50.0, 50.0], [0.0, -1.0]])
    td["goal_valid"] = torch.tensor([True, False, True, True])
    loss = CVAECurriculumLoss(model, CurriculumWeights(goal=1.0))
    out = model(td["pixels", "ego"], td["pixels", "exo"], td["input_ids"], td["attention_mask"],
                td["motion_increments"], td["has_images"])
    use = torch.tensor([True, False, False, True])  # sample 1 has no goal, sample 2 no images
    expected = (out["goal"][use] - td["goal"][use]).square().sum(-1).mean()
    torch.testing.assert_close(loss._goal(td, out["goal"], td["has_images"]), expected)
    del td["goal"]
    assert float(loss._goal(td, out["goal"], td["has_images"])) == 0.0


def test_vision_pooling_shrinks_the_fusion_sequence():
    pooled = IntentCVAE(_config(vision_pool=2, image_size=64, vision_config={**TINY_VISION, "patch_size": 8}))
    td = _batch()
    images = torch.randint(0, 256, (4, 64, 64, 3), dtype=torch.uint8)  # uint8 views are converted by the model
    tokens, keypoints = pooled._view_tokens(images, td["has_images"], 0, 4)
    assert tokens.shape == (4, 16, 32) and keypoints is None  # an 8 x 8 patch grid pooled 2 x 2; no keypoints
    with pytest.raises(ValueError, match="vision_pool=3 needs a square patch grid"):
        IntentCVAE(_config(vision_pool=3, image_size=64, vision_config={**TINY_VISION, "patch_size": 8}))._view_tokens(
            images, td["has_images"], 0, 4)


def test_goal_probe_r2_is_one_for_a_linear_goal_and_near_zero_for_noise():
    from physiflow.eval.intent_metrics import goal_probe_r2

    gen = torch.Generator().manual_seed(0)
    z_train, z_test = torch.randn(400, 8, generator=gen), torch.randn(200, 8, generator=gen)
    mix = torch.randn(8, 2, generator=gen)
    assert goal_probe_r2(z_train, z_train @ mix, z_test, z_test @ mix, ridge=1e-6) == pytest.approx(1.0, abs=1e-6)
    noise = goal_probe_r2(z_train, torch.randn(400, 2, generator=gen), z_test, torch.randn(200, 2, generator=gen))
    assert noise < 0.05
    with pytest.raises(ValueError, match="goal probe: need at least 2"):
        goal_probe_r2(z_train[:1], z_train[:1, :2], z_test, z_test[:, :2])


def test_curriculum_loss_reads_only_the_keys_set_with_set_keys():
    """TorchRL's test of ``set_keys``: every accepted key renamed, a tensordict holding only the renamed keys."""
    model = IntentCVAE(_config(odometry=True))
    td = _batch()
    td["goal"], td["goal_valid"] = torch.randn(4, 2), torch.ones(4, dtype=torch.bool)
    td["task_id"], td["odometry"] = torch.arange(4), torch.randn(4, 4)
    td["goal_pixel"], td["goal_pixel_valid"] = torch.rand(4, 2), torch.ones(4, dtype=torch.bool)
    default = CVAECurriculumLoss.default_keys()
    fields = {name: getattr(default, name) for name in vars(default)}
    loss = CVAECurriculumLoss(model, CurriculumWeights(goal=1.0))
    loss.set_keys(**{name: f"renamed_{name}" for name in fields})
    renamed = TensorDict({f"renamed_{name}": td[key] for name, key in fields.items()}, batch_size=[4])
    assert set(loss.in_keys) == set(renamed.keys())
    torch.manual_seed(0)
    out = loss(renamed)
    assert set(out.keys()) == set(loss.out_keys)
    torch.manual_seed(0)
    expected = CVAECurriculumLoss(model, CurriculumWeights(goal=1.0))(td)
    for key in out.keys():
        if key.startswith("loss_"):
            torch.testing.assert_close(out[key], expected[key])
    assert float(out["loss_goal"].detach()) > 0


def test_view_augmentation_shifts_and_brightens_without_changing_colours():
    from physiflow.trainers.intent import ViewAugmentation

    images = torch.zeros(64, 16, 16, 3, dtype=torch.uint8)
    images[:, 8, 8] = torch.tensor([200, 20, 20], dtype=torch.uint8)  # one red pixel
    out = ViewAugmentation(shift_px=2)(images, torch.Generator().manual_seed(0))
    assert out.dtype == torch.uint8 and out.shape == images.shape
    where = [torch.nonzero(o[..., 0]).tolist() for o in out]
    assert all(len(w) == 1 and abs(w[0][0] - 8) <= 2 and abs(w[0][1] - 8) <= 2 for w in where)
    assert len({tuple(w[0]) for w in where}) > 5  # shifts differ per image
    bright = ViewAugmentation(brightness=0.2)(images, torch.Generator().manual_seed(0))
    red = bright[:, 8, 8].float()
    assert red[:, 0].min() >= 159 and red[:, 0].max() <= 241 and (red[:, 1] / red[:, 0]).std() < 0.01
    assert torch.equal(ViewAugmentation()(images, torch.Generator()), images)
    with pytest.raises(ValueError, match="ViewAugmentation: shift_px must be"):
        ViewAugmentation(shift_px=-1)


def test_odometry_noise_perturbs_position_heading_and_time_by_the_given_sizes():
    from physiflow.trainers.intent import OdometryNoise

    odometry = torch.tensor([[1.0, -0.5, 0.3, 4.0]]).repeat(4000, 1)
    out = OdometryNoise(xy=0.3, heading=0.2, time_scale=0.25)(odometry, torch.Generator().manual_seed(0))
    assert out.shape == odometry.shape and torch.equal(odometry[0], torch.tensor([1.0, -0.5, 0.3, 4.0]))  # a copy
    offset = out - odometry
    assert offset[:, :2].std(0).tolist() == pytest.approx([0.3, 0.3], rel=0.1)
    assert float(offset[:, 2].std()) == pytest.approx(0.2, rel=0.1)
    assert float(out[:, 3].min()) >= 3.0 - 1e-5 and float(out[:, 3].max()) <= 5.0 + 1e-5  # 4 s, scaled 1 ± 0.25
    assert float(out[:, 3].std()) == pytest.approx(4.0 * 0.25 / 3**0.5, rel=0.1)  # uniform on the scale
    assert torch.equal(OdometryNoise()(odometry, torch.Generator()), odometry)
    with pytest.raises(ValueError, match="OdometryNoise: xy and heading must be"):
        OdometryNoise(time_scale=1.0)


def test_train_intent_fits_statistics_augments_and_logs(tmp_path):
    from torchrl.record.loggers.csv import CSVLogger

    from physiflow.trainers.intent import ViewAugmentation, train_intent

    gen = torch.Generator().manual_seed(0)
    n = 12
    samples = TensorDict({
        ("pixels", "ego"): torch.randint(0, 256, (n, 32, 32, 3), dtype=torch.uint8, generator=gen),
        ("pixels", "exo"): torch.randint(0, 256, (n, 32, 32, 3), dtype=torch.uint8, generator=gen),
        "input_ids": torch.randint(1, 64, (n, 8), generator=gen), "attention_mask": torch.ones(n, 8).long(),
        "motion_increments": 0.01 * torch.randn(n, 10, 38, generator=gen), "motion_mask": torch.ones(n, 10).bool(),
        "task_id": torch.arange(n) % 9, "episode": torch.arange(n), "has_images": torch.ones(n).bool(),
        "goal": torch.randn(n, 2, generator=gen), "goal_valid": torch.ones(n).bool()}, batch_size=[n])
    logger = CSVLogger(exp_name="intent", log_dir=str(tmp_path))
    model = train_intent(samples, steps=3, batch_size=4, image_size=32, progress=False, logger=logger, log_every=1,
                         model_kw={"latent_dim": 16, "fusion_dim": 32, "fusion_layers": 1, "fusion_heads": 2,
                                   "text_config": TINY_TEXT, "vision_pool": 2},
                         loss_kw={"goal": 1.0}, augmentation=ViewAugmentation(shift_px=2, brightness=0.1))
    assert not model.training
    torch.testing.assert_close(model.motion_std, samples["motion_increments"].reshape(-1, 38).std(0), rtol=1e-4,
                               atol=1e-7)
    logged = {p.stem for p in tmp_path.rglob("*.csv")}
    assert {"loss_recon", "loss_goal", "raw_kl"} <= logged
    from physiflow.trainers.intent import OdometryNoise

    with pytest.raises(ValueError, match="odometry_noise: the intent reads no odometry"):
        train_intent(samples, steps=1, batch_size=4, image_size=32, progress=False,
                     model_kw={"latent_dim": 16, "fusion_dim": 32, "fusion_layers": 1, "fusion_heads": 2,
                               "text_config": TINY_TEXT, "vision_pool": 2, "odometry": False},
                     odometry_noise=OdometryNoise(xy=0.1))


def test_odometry_token_moves_the_prior_and_is_required_when_configured(tmp_path):
    model = IntentCVAE(_config(odometry=True)).eval()
    td = _batch()
    odometry = torch.tensor([[0.0, 0.0, 0.0, 0.0], [1.0, 0.5, 3.0, 4.0]]).repeat(2, 1)
    model.fit_odometry_statistics(odometry)
    args = (td["pixels", "ego"], td["pixels", "exo"], td["input_ids"], td["attention_mask"])
    with torch.no_grad():
        moved = model.infer(*args, odometry) - model.infer(*args, odometry.flip(0))
    assert moved.abs().max() > 1e-4  # the prior reads the robot's progress
    with pytest.raises(ValueError, match="odometry"):
        model.infer(*args)
    with pytest.raises(ValueError, match="odometry"):
        IntentCVAE(_config()).fit_odometry_statistics(odometry)
    module = model.inference_module()
    assert ("observation", "odometry") in module.in_keys
    assert ("observation", "odometry") not in IntentCVAE(_config()).inference_module().in_keys
    loaded = IntentCVAE.load(model.save(tmp_path / "intent.safetensors"))
    torch.testing.assert_close(loaded.odometry_std, model.odometry_std)
    with torch.no_grad():
        torch.testing.assert_close(loaded.infer(*args, odometry), model.infer(*args, odometry))


def test_scene_views_name_the_camera_the_model_was_trained_on():
    old = IntentCVAE(_config())  # a checkpoint from before the camera fields: the G1 MJCF's mount
    assert old.scene_views == {"image_size": 32, "ego_pitch_deg": None, "ego_fovy_deg": None}
    new = IntentCVAE(_config(ego_pitch_deg=30.0, ego_fovy_deg=90.0))
    assert new.scene_views == {"image_size": 32, "ego_pitch_deg": 30.0, "ego_fovy_deg": 90.0}


def test_keypoint_tower_localises_a_coloured_blob_named_by_its_condition():
    """Two blobs (red and blue) at random places; the condition names one; a linear read-out of the tower's
    keypoints learns where the named one is within a short run (mean error well under the blobs' spread)."""
    from physiflow.modules.vision import KeypointTowerConfig, KeypointVisionTower

    torch.manual_seed(0)
    size, batch = 24, 64
    grid = torch.stack(torch.meshgrid(torch.linspace(-1, 1, size), torch.linspace(-1, 1, size), indexing="ij")[::-1])

    def scenes(n, gen):
        places = torch.rand(n, 2, 2, generator=gen) * 1.6 - 0.8  # [n, blob, (x, y)]
        images = torch.full((n, 3, size, size), -1.0)
        for blob, channel in ((0, 0), (1, 2)):
            near = ((grid[None] - places[:, blob, :, None, None]).square().sum(1) < 0.04)
            images[:, channel][near] = 1.0
        which = torch.randint(0, 2, (n,), generator=gen)
        return images, torch.nn.functional.one_hot(which, 2).float(), places[torch.arange(n), which]

    tower = KeypointVisionTower(KeypointTowerConfig(channels=16, keypoints=4), condition_dim=2)
    readout = torch.nn.Linear(4 * tower.hidden_size, 2)
    optimizer = torch.optim.Adam([*tower.parameters(), *readout.parameters()], lr=3e-3)
    gen = torch.Generator().manual_seed(0)
    for _ in range(300):
        images, condition, target = scenes(batch, gen)
        loss = (readout(tower(images, condition).flatten(1)) - target).square().mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    images, condition, target = scenes(256, torch.Generator().manual_seed(1))
    with torch.no_grad():
        error = (readout(tower(images, condition).flatten(1)) - target).norm(dim=-1).mean()
    spread = (target - target.mean(0)).norm(dim=-1).mean()
    assert error < 0.3 * spread, (float(error), float(spread))


def test_intent_with_the_keypoint_tower_trains_saves_and_loads(tmp_path):
    from physiflow.modules.vision import KeypointVisionTower

    model = IntentCVAE(_config(vision_tower="keypoints", vision_config={"channels": 8, "keypoints": 4}))
    assert isinstance(model.vision, KeypointVisionTower)
    assert all(p.requires_grad for p in model.vision.parameters())  # trained from scratch, no LoRA
    td = _batch()
    out = CVAECurriculumLoss(model)(td)
    total = sum(v for k, v in out.items() if k.startswith("loss_"))
    total.backward()
    assert model.vision.heatmaps.weight.grad.abs().sum() > 0
    loaded = IntentCVAE.load(model.eval().save(tmp_path / "kp.safetensors"))
    args = (td["pixels", "ego"], td["pixels", "exo"], td["input_ids"], td["attention_mask"])
    with torch.no_grad():
        torch.testing.assert_close(loaded.infer(*args), model.infer(*args))
    with pytest.raises(ValueError, match="vision_tower"):
        IntentCVAEConfig(vision_tower="resnet")
    with pytest.raises(ValueError, match="vision_pool"):
        IntentCVAEConfig(vision_tower="keypoints", vision_pool=2)


def test_progress_probe_reads_remaining_distance_and_turn_from_the_goal():
    """The remaining distance is the goal's norm and the remaining turn its bearing; a latent that holds them
    linearly scores R^2 1 on both parts, one that holds noise about 0."""
    import math

    import numpy as np

    from physiflow.eval.intent_metrics import _progress_probe
    from physiflow.motion.tasks import TASKS, remaining

    assert remaining("distance", np.array([3.0, 4.0])) == pytest.approx(5.0)
    assert remaining("turn", np.array([0.0, 1.0])) == pytest.approx(math.pi / 2)
    with pytest.raises(ValueError, match="progress kind"):
        remaining("height", np.zeros(2))
    gen = torch.Generator().manual_seed(0)

    def samples(n):
        task = torch.tensor([TASKS.index(t) for t in ("navigation_long", "turn_left")]).repeat(n // 2)
        goal = torch.rand(n, 2, generator=gen) * 2 + 0.1
        td = TensorDict({"task_id": task, "goal": goal, "goal_valid": torch.ones(n, dtype=torch.bool),
                         "has_images": torch.ones(n, dtype=torch.bool)}, [n])
        exact = torch.stack([goal.norm(dim=-1), torch.atan2(goal[:, 1], goal[:, 0])], -1).float()
        return td, torch.cat([exact, torch.randn(n, 6, generator=gen) * 1e-3], -1)

    (train, z_train), (test, z_test) = samples(400), samples(200)
    result = _progress_probe(z_train, train, z_test, test)
    assert result["progress_probe_r2[distance]"] > 0.99 and result["progress_probe_r2[turn]"] > 0.99
    noise = _progress_probe(torch.randn(400, 8, generator=gen), train, torch.randn(200, 8, generator=gen), test)
    assert noise["progress_probe_r2"] < 0.1


def test_pointer_term_pulls_the_first_ego_keypoint_onto_the_named_object():
    """The pointer term is the first ego keypoint's squared image-plane error on the samples with images whose
    object is in view; it trains the tower and is refused for a tower without keypoints."""
    model = IntentCVAE(_config(vision_tower="keypoints", vision_config={"channels": 8, "keypoints": 4}))
    td = _batch()
    td["goal_pixel"] = torch.tensor([[0.5, -0.5], [0.0, 0.0], [0.3, 0.3], [-0.9, 0.9]])
    td["goal_pixel_valid"] = torch.tensor([True, False, True, False])  # sample 2 has no images: not used
    loss = CVAECurriculumLoss(model, CurriculumWeights(pointer=2.0))
    out = loss(td)
    _, _, keypoints = model.encode_with_keypoints(td["pixels", "ego"], td["pixels", "exo"], td["input_ids"],
                                                  td["attention_mask"], td["has_images"])
    expected = (keypoints[0, 0] - td["goal_pixel"][0]).square().sum()
    torch.testing.assert_close(out["raw_pointer"], expected.detach())
    torch.testing.assert_close(out["loss_pointer"], 2.0 * expected)
    out["loss_pointer"].backward()
    assert model.vision.heatmaps.weight.grad.abs().sum() > 0
    assert float(CVAECurriculumLoss(model)(td)["loss_pointer"]) == 0.0  # off by default
    td["goal_pixel_valid"][:] = False
    assert float(loss(td)["raw_pointer"]) == 0.0  # no object in view
    with pytest.raises(ValueError, match="pointer"):
        CVAECurriculumLoss(IntentCVAE(_config()), CurriculumWeights(pointer=1.0))


def test_ego_ground_features_invert_the_camera_projection_onto_the_floor():
    """Floor points in front of the G1's ego camera (pitched 30 degrees down, fovy 90), projected with the scenes'
    own pinhole model, come back from their image positions: ground point x camera height = the point in the
    heading frame, and the ray is a unit vector pointing at it."""
    import math

    import mujoco
    import numpy as np

    from physiflow.envs.scene_layout import image_coordinates, set_camera
    from physiflow.modules.vision import HORIZON_MARGIN_DEG, ego_ground_features
    from physiflow.robot.g1 import EGO_CAMERA, load_g1_model

    model = load_g1_model()
    set_camera(model, EGO_CAMERA, pitch_deg=30.0, fovy_deg=90.0)
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    mujoco.mj_camlight(model, data)
    cam = model.camera(EGO_CAMERA).id
    pos, mat = data.cam_xpos[cam], data.cam_xmat[cam]
    rng = np.random.default_rng(0)
    points = np.column_stack([pos[0] + rng.uniform(0.8, 4.0, 64), pos[1] + rng.uniform(-1.5, 1.5, 64), np.zeros(64)])
    uv, depth = image_coordinates(points, pos, mat, 90.0)
    inside = (np.abs(uv) <= 1).all(1) & (depth > 0)
    assert inside.sum() > 20
    features = ego_ground_features(torch.as_tensor(uv[inside]), pitch_deg=30.0, fovy_deg=90.0)
    expected = points[inside, :2] - pos[:2]  # the upright G1 at the origin faces +x: the heading frame
    np.testing.assert_allclose(features[:, 3:].numpy() * pos[2], expected, atol=1e-6)
    ray = (points[inside] - pos) / np.linalg.norm(points[inside] - pos, axis=1, keepdims=True)
    np.testing.assert_allclose(features[:, :3].numpy(), ray, atol=1e-6)
    above = ego_ground_features(torch.tensor([[0.0, -1.0]]), pitch_deg=0.0, fovy_deg=90.0)  # 45 degrees up
    assert torch.isfinite(above).all()
    assert above[0, 3] == pytest.approx(1 / math.tan(math.radians(HORIZON_MARGIN_DEG)), rel=1e-5)
    with pytest.raises(ValueError, match="uv"):
        ego_ground_features(torch.zeros(3, 3), pitch_deg=30.0, fovy_deg=90.0)


def test_ego_ground_token_moves_the_prior_with_the_ego_keypoints_and_needs_the_camera():
    kw = {"vision_tower": "keypoints", "vision_config": {"channels": 8, "keypoints": 4}}
    with pytest.raises(ValueError, match="ego_ground"):
        IntentCVAEConfig(ego_ground=True, **kw)  # no camera
    with pytest.raises(ValueError, match="ego_ground"):
        IntentCVAEConfig(ego_ground=True, ego_pitch_deg=30.0, ego_fovy_deg=90.0)  # the SigLIP tower
    model = IntentCVAE(_config(ego_ground=True, ego_pitch_deg=30.0, ego_fovy_deg=90.0, **kw)).eval()
    td = _batch()
    args = (td["pixels", "ego"], td["pixels", "exo"], td["input_ids"], td["attention_mask"])
    with torch.no_grad():
        with_ground = model.infer(*args)
        model.ground_proj.weight.zero_()
        without = model.infer(*args)
    assert (with_ground - without).abs().max() > 1e-4
