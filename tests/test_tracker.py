"""Tracker modules, losses, trainer (tiny configs), checkpoints and evaluation."""

import json

import pytest
import torch

from physiflow.envs import make_env
from physiflow.losses import LinearSchedule, TrackingPPOBCLoss, teacher_ppo_loss
from physiflow.modules import MotionTracker, RunningNorm, TrackerConfig
from physiflow.motion import MotionLibrary, synthesize
from physiflow.trainers.tracker import TrackerTrainConfig, TrackerTrainer


@pytest.fixture(scope="module")
def clips():
    return [synthesize("raise_arm", seed=0).clip, synthesize("turn_left", seed=0).clip]


@pytest.fixture(scope="module")
def env(clips):
    return make_env("tracking", motions=clips, num_envs=2, seed=0)


@pytest.fixture
def tracker(env):
    tracker = MotionTracker(TrackerConfig.for_task(env.config, hidden=(32, 32)))
    spec = env.observation_spec
    assert tracker.config.student_dim == spec["observation", "student"].shape[-1]
    assert tracker.config.teacher_dim == spec["observation", "teacher"].shape[-1]
    return tracker


def test_running_norm_matches_batch_statistics_and_is_explicit():
    norm = RunningNorm(3, std_floor=0.1)
    data = torch.randn(1000, 3) * torch.tensor([2.0, 0.01, 1.0]) + torch.tensor([1.0, -3.0, 0.0])
    for chunk in data.split(100):
        norm.update(chunk)
    torch.testing.assert_close(norm.mean.float(), data.mean(0), atol=1e-5, rtol=0)
    torch.testing.assert_close(norm.var.float(), data.var(0, unbiased=False), atol=1e-4, rtol=1e-4)
    out = norm(data)
    assert abs(float(out[:, 0].std()) - 1) < 0.05
    assert float(out[:, 1].std()) < 0.2  # the std floor keeps a near-constant input from being amplified
    before = norm.count.clone()
    norm.train()
    norm(data)
    assert norm.count == before  # forward never updates statistics


def test_actors_and_critics_write_their_keys(env, tracker):
    with torch.no_grad():
        td = env.rollout(3, tracker.student_actor, break_when_any_done=False)
        tracker.teacher_critic(td)
    assert td["action"].shape == (2, 3, 29) and td["action_log_prob"].shape == (2, 3)
    assert td["state_value"].shape == (2, 3, 1)
    mean = tracker.deterministic_student()(td.clone())
    torch.testing.assert_close(mean["action"], td["loc"])


def test_teacher_ppo_loss_trains_the_teacher(env, tracker):
    with torch.no_grad():
        td = env.rollout(6, tracker.teacher_actor, break_when_any_done=False)
    loss = teacher_ppo_loss(tracker)
    out = loss(td.reshape(-1))
    assert {"loss_objective", "loss_critic"} <= set(out.keys())
    sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    assert tracker.teacher_head.net[0].weight.grad.abs().sum() > 0
    assert tracker.student_head.net[0].weight.grad is None


@pytest.mark.parametrize("bc_type", ["mse", "kl"])
def test_ppo_bc_loss_has_each_term_and_anneals(env, tracker, bc_type):
    with torch.no_grad():
        td = env.rollout(6, tracker.student_actor, break_when_any_done=False).reshape(-1)
    loss = TrackingPPOBCLoss(tracker.student_actor, tracker.student_critic, tracker.teacher_actor, bc_type=bc_type,
                             bc_coef=LinearSchedule(1.0, 0.0, 2), entropy_bonus=False)
    loss.make_value_estimator(gamma=0.99, lmbda=0.95)
    out = loss(td)
    assert {"loss_objective", "loss_critic", "loss_bc", "bc_coef", "bc_distance"} <= set(out.keys())
    assert float(out["bc_coef"]) == 1.0 and float(out["loss_bc"].detach()) > 0
    assert not out["bc_distance"].requires_grad
    loss.step_schedule()
    loss.step_schedule()
    assert float(loss(td)["bc_coef"]) == 0.0
    # labels given in the batch are used instead of the teacher network
    labelled = td.clone()
    labelled["teacher_loc"], labelled["teacher_scale"] = td["loc"], td["scale"]
    assert float(TrackingPPOBCLoss(tracker.student_actor, tracker.student_critic, bc_type=bc_type,
                                   ppo_coeff=0.0).bc_distance(labelled)) == pytest.approx(0.0, abs=1e-6)
    loss.set_keys(teacher_loc="labels_loc")
    assert loss.tensor_keys.teacher_loc == "labels_loc"


def test_bc_needs_a_teacher_or_labels(env, tracker):
    with torch.no_grad():
        td = env.rollout(2, tracker.student_actor, break_when_any_done=False).reshape(-1)
    loss = TrackingPPOBCLoss(tracker.student_actor, tracker.student_critic, ppo_coeff=0.0)
    with pytest.raises(KeyError, match="teacher_loc"):
        loss(td)
    with pytest.raises(ValueError, match="bc_type"):
        TrackingPPOBCLoss(tracker.student_actor, tracker.student_critic, bc_type="l1")


def test_checkpoint_round_trip(tracker, tmp_path):
    tracker.teacher_norm.update(torch.randn(50, tracker.config.teacher_dim))
    path = tracker.save(tmp_path / "t.safetensors")
    loaded = MotionTracker.load(path)
    for (name, a), (_, b) in zip(tracker.state_dict().items(), loaded.state_dict().items(), strict=True):
        torch.testing.assert_close(a, b, msg=name)
    assert b"pickle" not in path.read_bytes()[:200]
    with pytest.raises(FileNotFoundError):
        MotionTracker.load(tmp_path / "missing.safetensors")


def test_trainer_runs_teacher_then_student_and_resumes(clips, tmp_path):
    library = MotionLibrary(clips, with_bodies=False)
    config = TrackerTrainConfig.paper(num_envs=2, steps_per_env=8, total_frames=48, epochs=2, minibatches=2,
                                      checkpoint_every=1, eval_every=2, eval_clips=1, collector="sync")
    teacher = TrackerTrainer(library, config, tmp_path / "t", eval_library=library)
    row = teacher.train()
    assert teacher.frames == 48 and teacher.iteration == 3
    assert (tmp_path / "t" / "checkpoints" / "teacher.safetensors").is_file()
    logs = list((tmp_path / "t" / "logs").rglob("*.csv"))
    assert logs, "CSV logs are written"
    resumed = TrackerTrainer(library, config, tmp_path / "t")
    resumed.load_checkpoint(tmp_path / "t" / "checkpoints")
    assert resumed.frames == 48 and resumed.iteration == teacher.iteration
    original, restored = teacher.optimizer.state_dict()["state"], resumed.optimizer.state_dict()["state"]
    assert original.keys() == restored.keys()
    for pid, entry in original.items():
        torch.testing.assert_close(entry["exp_avg"], restored[pid]["exp_avg"])
    student_cfg = TrackerTrainConfig.paper(phase="student", num_envs=2, steps_per_env=8, total_frames=16, epochs=1,
                                           collector="async")
    student = TrackerTrainer(library, student_cfg, tmp_path / "s", tracker=teacher.tracker)
    frozen = teacher.tracker.teacher_head.net[0].weight.clone()
    row = student.train()
    assert "loss_bc" in row
    torch.testing.assert_close(student.tracker.teacher_head.net[0].weight, frozen)  # the teacher stays fixed


def test_eval_cli_on_synthesized_motions(tracker, tmp_path):
    from physiflow.eval.__main__ import main

    path = tracker.save(tmp_path / "s.safetensors")
    out = tmp_path / "eval.json"
    assert main(["tracking", "--checkpoint", str(path), "--synthesized", "1", "--json", str(out),
                 "--timestep", "0.005", "--contacts", "pairs", "--solver", "fast"]) == 0
    result = json.loads(out.read_text())
    assert (result["contacts"], result["solver"]) == ("pairs", "fast")  # the training physics, as asked
    assert set(result["synthesized_per_task"]) == {"navigation_long", "navigation_short", "navigate_sit",
                                                   "navigate_circle", "stand_up", "locomotion", "turn_around",
                                                   "turn_left", "raise_arm"}
    for summary in result["synthesized_per_task"].values():
        assert 0.0 <= summary["success_rate"] <= 1.0 and summary["body_pos_error_mm"] >= 0
        assert 0.0 <= summary["anchor_success_rate"] <= summary["success_rate"]
        assert summary["anchor_pos_error_end_m"] >= 0 and summary["heading_error_end_rad"] >= 0
    assert main(["tracking", "--checkpoint", str(path), "--synthesized", "1", "--tasks", "stand_up", "--json",
                 str(out), "--timestep", "0.005", "--contacts", "pairs", "--solver", "fast"]) == 0
    assert list(json.loads(out.read_text())["synthesized_per_task"]) == ["stand_up"]


def test_eval_on_real_clips(tracker, g1_moves_dir, tmp_path):
    from physiflow.eval.tracking import evaluate_tracker
    from physiflow.motion import MotionClip

    clip = MotionClip.from_csv(g1_moves_dir / "bonus" / "B_HandsUp.csv", fps=60).slice(0, 60)
    result = evaluate_tracker(tracker, [clip], timestep=0.005)
    assert result["rows"][0]["clip"] == "B_HandsUp"
    assert result["summary"]["clips"] == 1


def test_losses_see_the_updated_normalisation_statistics(env, tracker):
    """Regression: a functional loss kept its own copy of the RunningNorm buffers, so after the trainer
    updated the statistics the loss's log-probs no longer matched the collector's (KL ~0.1 at lr -> 0)."""
    with torch.no_grad():
        td = env.rollout(4, tracker.teacher_actor, break_when_any_done=False).reshape(-1)
    loss = teacher_ppo_loss(tracker)
    tracker.update_normalizers(td)
    with torch.no_grad():
        fresh = env.rollout(4, tracker.teacher_actor, break_when_any_done=False).reshape(-1)
    assert abs(float(loss(fresh)["kl_approx"])) < 1e-5


def test_checkpoints_of_the_earlier_metadata_layout_still_load(tmp_path):
    from dataclasses import asdict

    from safetensors.torch import save_model

    tracker = MotionTracker(TrackerConfig(student_dim=12, teacher_dim=20, hidden=(8,)))
    legacy = {"tracker_config": json.dumps(asdict(tracker.config))}
    save_model(tracker, str(tmp_path / "old.safetensors"), metadata=legacy)
    loaded = MotionTracker.load(tmp_path / "old.safetensors")
    obs = torch.randn(3, 12)
    torch.testing.assert_close(loaded.student_head(obs)[0], tracker.student_head(obs)[0])
    with pytest.raises(ValueError, match="not a MotionTracker checkpoint"):
        save_model(tracker, str(tmp_path / "foreign.safetensors"), metadata={"kind": "Other", "config": "{}"})
        MotionTracker.load(tmp_path / "foreign.safetensors")


def test_async_collection_shares_the_library_and_follows_the_trained_policy(clips, tmp_path):
    library = MotionLibrary(clips, with_bodies=False)
    config = TrackerTrainConfig.paper(num_envs=2, steps_per_env=16, total_frames=64, epochs=1, collector="async")
    trainer = TrackerTrainer(library, config, tmp_path)
    trainer.tracker.teacher_head.log_std.data.fill_(1.0)  # wild actions: the robot falls within the run
    before = library.bin_failure.clone()
    trainer.train()
    assert trainer.frames == 64
    assert not torch.equal(library.bin_failure, before), "episode outcomes in the collector process reach us"
    collector = trainer._make_collector(5 * config.frames_per_batch)
    try:
        trainer.tracker.teacher_norm.update(torch.randn(64, config_teacher_dim(trainer)) * 3 + 1)
        trainer.tracker.teacher_head.log_std.data.fill_(-3.0)
        collector.update_policy_weights_()
        *_, last = collector  # the last batch starts after the weights were sent
    finally:
        trainer._shutdown(collector)
    with torch.no_grad():
        loc, scale = trainer.tracker.teacher_head(last["observation", "teacher"])
    torch.testing.assert_close(last["loc"], loc)  # normalisation statistics (buffers) travel with the weights
    torch.testing.assert_close(last["scale"], scale)


def config_teacher_dim(trainer):
    return trainer.env.observation_spec["observation", "teacher"].shape[-1]


def test_resuming_on_another_library_restarts_its_sampling_weights(clips, tmp_path):
    config = TrackerTrainConfig(num_envs=2, steps_per_env=8, total_frames=16, epochs=1, collector="sync")
    trainer = TrackerTrainer(MotionLibrary(clips, with_bodies=False), config, tmp_path)
    trainer.library.bin_failure.fill_(0.5)
    trainer.save_checkpoint()
    other = TrackerTrainer(MotionLibrary(clips[:1], with_bodies=False), config, tmp_path)
    with pytest.warns(UserWarning, match="restart uniform"):
        other.load_checkpoint(tmp_path / "checkpoints")
    assert other.iteration == trainer.iteration and not other.library.bin_failure.any()
    same = TrackerTrainer(MotionLibrary(clips, with_bodies=False), config, tmp_path)
    same.load_checkpoint(tmp_path / "checkpoints")
    assert torch.all(same.library.bin_failure == 0.5)


def test_a_tracker_widened_for_new_inputs_acts_as_before():
    """with_inputs_inserted: the old tracker's outputs, whatever the new inputs hold."""
    old = MotionTracker(TrackerConfig(student_dim=12, teacher_dim=20, hidden=(8,)))
    with torch.no_grad():
        for p in old.parameters():
            p.normal_()
    old.student_norm.update(torch.randn(50, 12) * 3)
    old.teacher_norm.update(torch.randn(50, 20) * 2)
    new = old.with_inputs_inserted(student_at=12, teacher_at=12, count=3,
                                   config=TrackerConfig(student_dim=15, teacher_dim=23, hidden=(8,),
                                                        anchor_observation="orientation"))
    student, teacher = torch.randn(4, 12), torch.randn(4, 20)
    grown_student = torch.cat([student, torch.randn(4, 3)], dim=1)
    grown_teacher = torch.cat([teacher[:, :12], torch.randn(4, 3), teacher[:, 12:]], dim=1)
    torch.testing.assert_close(new.student_head(grown_student)[0], old.student_head(student)[0])
    torch.testing.assert_close(new.teacher_value(grown_teacher), old.teacher_value(teacher))
    assert new.config.tracking_contract()["anchor_observation"] == "orientation"
    with pytest.raises(ValueError, match="must be the old ones"):
        old.with_inputs_inserted(student_at=12, teacher_at=12, count=2, config=new.config)


def test_damaged_checkpoints_are_refused_by_file_name(tmp_path):
    tracker = MotionTracker(TrackerConfig(student_dim=12, teacher_dim=20, hidden=(8,)))
    path = tracker.save(tmp_path / "t.safetensors")
    data = bytearray(path.read_bytes())
    truncated = tmp_path / "truncated.safetensors"
    truncated.write_bytes(bytes(data[: len(data) // 2]))
    with pytest.raises(ValueError, match=r"truncated\.safetensors: damaged"):
        MotionTracker.load(truncated)
    nan = tmp_path / "nan.safetensors"
    with torch.no_grad():
        tracker.student_head.net[0].weight[0, 0] = float("nan")
    tracker.save(nan)
    with pytest.raises(ValueError, match=r"nan\.safetensors: non-finite values"):
        MotionTracker.load(nan)


def test_async_batches_are_measured_from_the_proximal_policy(tmp_path):
    """The asynchronous collector's batch comes from the policy one update older: its log-probs are replaced
    by the current policy's (decoupled PPO's proximal policy), so that the KL-adaptive rate sees this update."""
    library = MotionLibrary([synthesize("raise_arm", seed=0).clip], with_bodies=False)
    trainer = TrackerTrainer(library, TrackerTrainConfig.paper(num_envs=2, steps_per_env=4, collector="sync"),
                             tmp_path)
    collector = trainer._make_collector(8)
    batch = next(iter(collector))
    collector.shutdown()
    key = trainer.loss.tensor_keys.sample_log_prob
    recorded = batch[key].clone()
    trainer._use_proximal_log_probs(batch)
    torch.testing.assert_close(batch[key], recorded)  # the same policy: the same log-probs
    with torch.no_grad():
        trainer.tracker.teacher_head.net[-1].bias.add_(0.05)  # the policy moved on
    trainer._use_proximal_log_probs(batch)
    assert not torch.allclose(batch[key], recorded)
    expected = trainer.actor.get_dist(batch).log_prob(batch["action"])
    torch.testing.assert_close(batch[key], expected)


def test_eval_tracking_usage_errors_exit_2(tmp_path, capsys):
    from physiflow.eval.__main__ import main

    for args, message in ((["--synthesized", "-1"], "--synthesized must be >= 0"),
                          (["--synthesized", "1", "--timestep", "-0.001"], "must be a finite number > 0"),
                          (["--synthesized", "1", "--timestep", "0.003"], "must be a multiple of it"),
                          (["--synthesized", "1", "--contacts", "some"], "unknown contact preset"),
                          (["--synthesized", "1", "--solver", "slow"], "unknown solver preset"),
                          (["--synthesized", "1", "--tasks", "fly"], "--tasks: unknown ['fly']")):
        with pytest.raises(SystemExit) as exit_info:
            main(["tracking", *args, "--json", str(tmp_path / "x.json")])
        assert exit_info.value.code == 2 and message in capsys.readouterr().err


def test_armature_gains_follow_the_second_order_rule_and_unknown_schemes_are_named():
    import math

    import numpy as np

    from physiflow.envs import TrackingConfig
    from physiflow.robot import SERVO_SCHEMES, pd_gain_arrays, servo_scheme
    from physiflow.robot.g1 import G1_JOINT_NAMES, motor_armature

    kp, kd = pd_gain_arrays(SERVO_SCHEMES["armature"].gains)
    armature = np.array([motor_armature(j) for j in G1_JOINT_NAMES])
    w = 2 * math.pi * 10
    assert kp == pytest.approx(armature * w * w) and kd == pytest.approx(4 * armature * w)
    knee, wrist = G1_JOINT_NAMES.index("left_knee_joint"), G1_JOINT_NAMES.index("left_wrist_yaw_joint")
    assert kp[knee] == pytest.approx(99.1, abs=0.05) and kp[wrist] == pytest.approx(16.8, abs=0.05)  # BeyondMimic's
    with pytest.raises(ValueError, match=r"unknown PD gain scheme 'soft'.*armature.*stiff"):
        servo_scheme("soft")
    with pytest.raises(ValueError, match="unknown PD gain scheme"):
        TrackingConfig(pd_gains="soft")
    with pytest.raises(ValueError, match="unknown action_scaling"):
        TrackingConfig(action_scaling="cubic")


def test_torque_scaled_actions_lie_in_unit_box_and_reach_the_torque_limit():
    import numpy as np

    from physiflow.envs import make_env
    from physiflow.envs.config import joint_action_scale
    from physiflow.robot import SERVO_SCHEMES, pd_gain_arrays, torque_limits

    env = make_env("tracking", num_envs=1, pd_gains="armature", action_scaling="torque")
    assert float(env.action_spec.space.high.max()) == 1.0 and float(env.action_spec.space.low.min()) == -1.0
    scale = joint_action_scale(action_scaling="torque", action_scale=0.25, pd_gains="armature")
    kp, _ = pd_gain_arrays(SERVO_SCHEMES["armature"].gains)
    assert np.allclose(scale * kp, torque_limits())


def test_the_pairs_contact_preset_keeps_the_feet_on_the_floor():
    import mujoco
    import numpy as np

    from physiflow.envs import TrackingConfig
    from physiflow.envs.suite import tracking_spec
    from physiflow.robot import stand_qpos

    with pytest.raises(ValueError, match=r"unknown contact preset 'some'.*full.*pairs"):
        TrackingConfig(contacts="some")
    with pytest.raises(ValueError, match="unknown solver preset"):
        TrackingConfig(solver="slow")
    model = tracking_spec(TrackingConfig(contacts="pairs", solver="fast")).compile()
    assert model.opt.iterations == 4 and model.opt.ls_iterations == 6
    data = mujoco.MjData(model)
    data.qpos[:] = stand_qpos(model)
    data.ctrl[:] = data.qpos[7:]
    for _ in range(1000):  # 1 s standing under the stiff servos
        mujoco.mj_step(model, data)
    names = {tuple(sorted((model.geom(c.geom1).name, model.geom(c.geom2).name))) for c in data.contact[:data.ncon]}
    assert names and names <= {("floor", "left_foot"), ("floor", "right_foot")}
    assert 0.7 < data.qpos[2] < 0.85 and np.isfinite(data.qpos).all()


def test_the_pairs_contact_preset_sees_every_chair_contact_of_the_full_model_in_the_seated_pose():
    """Seated, the hands rest on the seat's edge: a preset that lets them through trains a policy that the
    evaluation's chair pushes over as it rises."""
    import mujoco

    from physiflow.envs import TrackingConfig
    from physiflow.envs.scene_layout import SEAT_BODY, place_seat
    from physiflow.envs.suite import tracking_spec
    from physiflow.motion import synthesize
    from physiflow.motion.clip import Seat

    motion = synthesize("stand_up", seed=0)
    touching = {}
    for contacts in ("full", "pairs"):
        model = tracking_spec(TrackingConfig(contacts=contacts)).compile()
        place_seat(model, Seat.of_metadata(motion.metadata))
        data = mujoco.MjData(model)
        data.qpos[:] = motion.clip.qpos[0]
        mujoco.mj_forward(model, data)
        names = (tuple(sorted((model.geom(c.geom1).name, model.geom(c.geom2).name))) for c in data.contact[:data.ncon])
        touching[contacts] = {pair for pair in names if any(n.startswith(SEAT_BODY) for n in pair)}
    assert any("hand" in " ".join(pair) for pair in touching["full"])  # the case this preset exists for
    assert touching["full"] <= touching["pairs"], touching["full"] - touching["pairs"]


def test_the_asymmetric_stage_trains_the_student_with_a_privileged_critic_and_resumes(tmp_path):
    from physiflow.envs.tracking import default_tracking_clips
    from physiflow.losses import asymmetric_ppo_loss
    from physiflow.motion.library import MotionLibrary
    from physiflow.trainers.tracker import TrackerTrainConfig, TrackerTrainer

    library = MotionLibrary(list(default_tracking_clips()[:2]), with_bodies=False)
    config = TrackerTrainConfig(num_envs=2, steps_per_env=4, total_frames=16, collector="sync",
                                world_every_minutes=0.0, checkpoint_every=1)
    trainer = TrackerTrainer(library, config, tmp_path)
    loss = asymmetric_ppo_loss(trainer.tracker)
    assert loss.actor_network.in_keys[0] == ("observation", "student")
    assert loss.critic_network.in_keys == [("observation", "teacher")]
    assert trainer.tracker.config.pd_gains == "armature" and trainer.tracker.config.action_scaling == "torque"
    trainer.train()
    assert trainer.frames == 16 and (tmp_path / "checkpoints" / "ppo_state.safetensors").is_file()
    resumed = TrackerTrainer(library, TrackerTrainConfig(**{**config.__dict__, "total_frames": 32}), tmp_path)
    resumed.load_checkpoint(tmp_path / "checkpoints")
    assert resumed.frames == 16 and resumed.iteration == 2
    for a, b in zip(resumed.tracker.parameters(), trainer.tracker.parameters(), strict=True):
        assert torch.equal(a, b)
    resumed.train()
    assert resumed.frames == 32


def test_a_tracker_is_refused_by_an_env_of_another_contract_naming_both():
    from physiflow.envs import TrackingConfig, make_env
    from physiflow.modules.tracker import MotionTracker, TrackerConfig

    tracker = MotionTracker(TrackerConfig.for_task(TrackingConfig(anchor_observation="none")))
    with pytest.raises(ValueError, match=r"pd_gains.*\('armature', 'stiff'\)"):
        tracker.check_task(TrackingConfig(anchor_observation="none", pd_gains="armature"))
    with pytest.raises(ValueError, match=r"takes 506-d observations.*got 515-d.*tracker\.make_env"):
        make_env("tracking", num_envs=1).rollout(1, tracker.deterministic_student())
    with pytest.raises(ValueError, match="differ from the tracker's contract"):
        tracker.make_env(num_envs=1, anchor_observation="pose")
    td = tracker.make_env(num_envs=2).rollout(2, tracker.deterministic_student())
    assert td.shape == (2, 2)


def test_the_pelvis_assist_falls_linearly_to_zero_over_its_frames_and_reaches_the_collectors_envs(tmp_path):
    """``assist_frames=(first, last)``: scale 1 until ``first``, linear to 0 at ``last``; the trainer writes it into
    a shared 0-d tensor that its envs read (here the sync collector's own env), logged per batch; bad schedules
    are refused by name."""
    from physiflow.motion import synthesize
    from physiflow.motion.library import MotionLibrary
    from physiflow.trainers.tracker import TrackerTrainConfig, TrackerTrainer

    config = TrackerTrainConfig(num_envs=2, steps_per_env=4, total_frames=16, collector="sync",
                                world_every_minutes=0.0, assist_frames=(8, 24))
    assert [config.assist_scale_at(f) for f in (0, 8, 16, 24, 40)] == [1.0, 1.0, 0.5, 0.0, 0.0]
    assert TrackerTrainConfig().assist_scale_at(0) == 0.0  # no assist by default
    library = MotionLibrary([synthesize("stand_up", seed=0).clip], with_bodies=False)
    trainer = TrackerTrainer(library, config, tmp_path)
    assert trainer.assist_scale.is_shared()  # an async collector's process reads the same memory
    trainer.train()
    assert trainer.frames == 16 and trainer.env.base_env.assist_scale == 0.5
    logged = (tmp_path / "logs" / "ppo" / "scalars" / "assist_scale.csv").read_text().split()
    assert [float(row.split(",")[1]) for row in logged] == [1.0, 1.0]  # each batch's scale, collected before
    for bad in ((10, 10), (-1, 5)):
        with pytest.raises(ValueError, match="assist_frames"):
            TrackerTrainConfig(assist_frames=bad)
    with pytest.raises(ValueError, match="assist_frames needs backend='mujoco'"):
        TrackerTrainConfig(assist_frames=(0, 10), backend="warp", contacts="full", collector="sync")


def test_a_world_check_of_no_episodes_is_refused_by_name():
    from physiflow.trainers.tracker import TrackerTrainConfig

    assert TrackerTrainConfig(world_episodes=3).world_episodes == 3
    for bad in (0, -1):
        with pytest.raises(ValueError, match="world_episodes must be >= 1"):
            TrackerTrainConfig(world_episodes=bad)


def test_the_world_check_runs_a_systems_planner_with_the_tracker_being_trained(tmp_path, make_tiny_brains):
    """``world_variant="physiflow"``: the check runs the given system with the trainer's tracker in place of its
    own, logs its figures under the variant's name and keeps its best policy apart from the ground truth's."""
    from safetensors import safe_open

    from physiflow.modules.system import PhysiFlowSystem
    from physiflow.motion import synthesize
    from physiflow.motion.library import MotionLibrary
    from physiflow.trainers.tracker import TrackerTrainConfig, TrackerTrainer

    intent, flow, tracker = make_tiny_brains()
    system = PhysiFlowSystem(intent=intent, tracker=tracker, flow=flow)
    library = MotionLibrary([synthesize("raise_arm", seed=0).clip], with_bodies=False)
    config = TrackerTrainConfig(num_envs=2, steps_per_env=4, total_frames=8, collector="sync",
                                world_variant="physiflow", world_tasks=("raise_arm",))
    trainer = TrackerTrainer(library, config, tmp_path, world_system=system)
    result = trainer._world_checkpoint()
    assert set(result) == {"physiflow_world_success", "physiflow_world_falls", "physiflow_world_success_raise_arm"}
    assert trainer.best_checkpoint.name == "best_ppo_physiflow.safetensors" and trainer.best_checkpoint.is_file()
    with safe_open(str(trainer.best_checkpoint), framework="pt") as f:
        assert f.metadata()["world_variant"] == "physiflow"
    assert system.tracker is tracker  # the system itself keeps its own tracker
    with pytest.raises(ValueError, match="world_system"):
        TrackerTrainer(library, config, tmp_path / "b")
    with pytest.raises(ValueError, match="world_system"):
        TrackerTrainer(library, TrackerTrainConfig(num_envs=2, collector="sync"), tmp_path / "c", world_system=system)
    with pytest.raises(ValueError, match="world_variant"):
        TrackerTrainConfig(world_variant="leverb")
    with pytest.raises(ValueError, match="world_tasks"):
        TrackerTrainConfig(world_tasks=("fly",))


def test_a_system_takes_another_tracker_and_shares_its_other_brains(make_tiny_brains):
    from physiflow.modules.system import PhysiFlowSystem
    from physiflow.modules.tracker import MotionTracker, TrackerConfig

    intent, flow, tracker = make_tiny_brains()
    system = PhysiFlowSystem(intent=intent, tracker=tracker, flow=flow)
    other = MotionTracker(TrackerConfig(student_dim=506, teacher_dim=755))
    swapped = system.with_tracker(other)
    assert swapped.tracker is other and system.tracker is tracker
    assert swapped.intent is system.intent and swapped.flow is system.flow and swapped.hierarchy == system.hierarchy
    with pytest.raises(TypeError, match="MotionTracker"):
        system.with_tracker(flow)
