"""The task readout: the intent's latent in the task oracle's layout, carried by odometry; its loss, its fit and
a system that plans on it."""

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from physiflow.envs.scene_layout import EGO_FOVY_DEG, EGO_PITCH_DEG
from physiflow.losses.readout import TaskReadoutLoss
from physiflow.modules.hierarchy import hierarchical_env, hierarchical_scene_env
from physiflow.modules.leverb import LatentVerbConfig, LatentVerbPolicy
from physiflow.modules.readout import TaskReadout, TaskReadoutConfig, current_frame_tasks, start_to_current
from physiflow.modules.system import PhysiFlowSystem
from physiflow.motion.tasks import (
    NUM_TASKS,
    ORACLE_DIM,
    ORACLE_FACING,
    ORACLE_GOAL,
    ORACLE_HAS_GOAL,
    ORACLE_SIDE,
    PROGRESS_ORACLE_DIM,
    TASKS,
    task_id,
    task_oracle,
)
from physiflow.trainers.readout import closed_loop_readout_samples, fit_task_readout, readout_targets

LATENT = 16


def _fixed_readout(task: str, goal, side: float, facing, *, goal_frame: str = "seen") -> TaskReadout:
    """A readout that says the same for every latent: its trunk is zero, its heads' bias holds the answer."""
    readout = TaskReadout(TaskReadoutConfig(intent_dim=4, hidden_dim=8, goal_frame=goal_frame))
    with torch.no_grad():
        readout.heads.weight.zero_()
        bias = torch.zeros(NUM_TASKS + 5)
        bias[task_id(task)] = 5.0
        bias[NUM_TASKS : NUM_TASKS + 2] = torch.tensor(goal)
        bias[NUM_TASKS + 2] = side
        bias[NUM_TASKS + 3 :] = torch.tensor(facing)
        readout.heads.bias.copy_(bias)
    return readout.eval()


def test_estimates_move_from_the_start_frame_into_the_current_one_by_the_odometry():
    # the robot walked 1 m ahead and turned left a quarter turn: a goal at (1, 2) of the start is 2 m ahead of
    # it, and a chair that faced ahead at the start faces its right
    estimates = {"goal": torch.tensor([[1.0, 2.0]]), "facing": torch.tensor([[1.0, 0.0]])}
    odometry = torch.tensor([[1.0, 0.0, math.pi / 2, 3.0]])
    moved = start_to_current(estimates, odometry)
    torch.testing.assert_close(moved["goal"], torch.tensor([[2.0, 0.0]]), atol=1e-6, rtol=0)
    torch.testing.assert_close(moved["facing"], torch.tensor([[0.0, -1.0]]), atol=1e-6, rtol=0)
    # the same as the oracle computes from the world poses: start at the origin facing +x, now at (1, 0) facing +y
    oracle = task_oracle("navigation_short", {"target_position": [1.0, 2.0]}, np.array([[1.0, 0.0]]),
                         np.array([math.pi / 2]))
    np.testing.assert_allclose(moved["goal"].numpy(), oracle[:, ORACLE_GOAL], atol=1e-6)


def test_each_task_is_estimated_where_it_is_seen_or_carried_from_the_start_by_the_odometry(tmp_path):
    odometry = torch.tensor([[1.0, 0.0, math.pi / 2, 3.0]])  # as above: 1 m ahead, a quarter turn left
    z = torch.randn(1, 4)
    moved, as_seen = torch.tensor([[2.0, 0.0]]), torch.tensor([[1.0, 2.0]])
    for task, frame, expected in (("navigation_short", "start", moved), ("navigation_short", "current", as_seen),
                                  ("navigation_short", "seen", as_seen), ("turn_left", "seen", moved),
                                  ("turn_left", "current", as_seen)):
        readout = _fixed_readout(task, [1.0, 2.0], 0.0, [1.0, 0.0], goal_frame=frame)
        torch.testing.assert_close(readout.features(z, odometry)[:, ORACLE_GOAL], expected, atol=1e-6, rtol=0)
    # "seen": the walks to an item or a chair in the current frame, the rest (turns, a distance, standing up) not
    assert [TASKS[i] for i in current_frame_tasks("seen").nonzero()[:, 0]] == [
        "navigation_long", "navigation_short", "navigate_sit", "navigate_circle"]
    at_sample, at_start = torch.zeros(2, ORACLE_DIM), torch.ones(2, ORACLE_DIM)
    at_sample[0, task_id("navigate_sit")], at_sample[1, task_id("stand_up")] = 1.0, 1.0
    targets = readout_targets(at_sample, at_start, "seen")
    assert torch.equal(targets[0], at_sample[0]) and torch.equal(targets[1], at_start[1])
    # a readout saved before goal_frame existed estimated in the start frame, and loads as one
    from physiflow.modules.checkpoint import save_checkpoint

    legacy = {"intent_dim": 4, "hidden_dim": 8, "inputs": ["feature"]}
    save_checkpoint(readout, tmp_path / "legacy.safetensors", kind="TaskReadout", config=legacy)
    assert TaskReadout.load(tmp_path / "legacy.safetensors").config.goal_frame == "start"
    with pytest.raises(ValueError, match="goal_frame must be one of"):
        TaskReadoutConfig(goal_frame="world")


def test_features_hold_each_estimate_only_where_the_task_has_it():
    odometry = torch.zeros(3, 4)
    z = torch.randn(3, 4)
    nav = _fixed_readout("navigation_short", [2.0, 1.0], 0.7, [3.0, 4.0]).features(z, odometry)
    expected = np.zeros(ORACLE_DIM)
    expected[task_id("navigation_short")], expected[ORACLE_GOAL], expected[ORACLE_HAS_GOAL] = 1.0, [2.0, 1.0], 1.0
    np.testing.assert_allclose(nav.detach().numpy(), np.repeat(expected[None], 3, 0), atol=1e-6)
    arm = _fixed_readout("raise_arm", [2.0, 1.0], -0.3, [3.0, 4.0]).features(z, odometry)
    assert (arm[:, ORACLE_GOAL] == 0).all() and (arm[:, ORACLE_HAS_GOAL] == 0).all()
    assert (arm[:, ORACLE_SIDE] == -1).all() and (arm[:, ORACLE_FACING] == 0).all()
    sit = _fixed_readout("navigate_sit", [2.0, 1.0], 0.5, [3.0, 4.0]).features(z, odometry)
    torch.testing.assert_close(sit[:, ORACLE_FACING], torch.tensor([[0.6, 0.8]]).expand(3, 2))
    assert (sit[:, ORACLE_SIDE] == 0).all()
    with pytest.raises(ValueError, match="odometry"):
        _fixed_readout("turn_left", [0.0, 1.5], 0.0, [1.0, 0.0]).features(z, torch.zeros(3, 3))
    with pytest.raises(ValueError, match=r"\[B, 4\]"):
        _fixed_readout("turn_left", [0.0, 1.5], 0.0, [1.0, 0.0])(torch.zeros(3, 5))


def test_the_loss_trains_each_head_only_on_the_samples_whose_task_has_it():
    readout = TaskReadout(TaskReadoutConfig(intent_dim=4, hidden_dim=8))
    oracle = torch.as_tensor(np.concatenate([task_oracle("raise_arm", {"side": "left"}, np.zeros((2, 2)), np.zeros(2)),
                                             task_oracle("turn_left", {"turn_angle": 1.5}, np.zeros((2, 2)),
                                                         np.zeros(2))]), dtype=torch.float32)
    loss = TaskReadoutLoss(readout)
    loss.set_keys(z_vl="latent")
    assert loss.in_keys == ["latent", "oracle"]
    out = loss(TensorDict({"latent": torch.randn(4, 4), "oracle": oracle}, [4]))
    assert set(out.keys()) == set(loss.out_keys)
    assert not out["task_accuracy"].requires_grad and not out["goal_error_m"].requires_grad
    arm_only = loss(TensorDict({"latent": torch.randn(2, 4), "oracle": oracle[:2]}, [2]))
    assert arm_only["loss_goal"] == 0 and arm_only["loss_facing"] == 0 and arm_only["loss_side"] > 0


def test_a_fitted_readout_recovers_features_the_latents_hold():
    generator = torch.Generator().manual_seed(0)
    tasks = torch.randint(NUM_TASKS, (2000,), generator=generator)
    oracle = torch.zeros(2000, ORACLE_DIM)
    oracle[torch.arange(2000), tasks] = 1.0
    oracle[:, ORACLE_GOAL] = torch.rand(2000, 2, generator=generator) * 4 - 2
    z = torch.cat([oracle, torch.randn(2000, 4, generator=generator)], dim=1) @ torch.randn(ORACLE_DIM + 4, 24,
                                                                                          generator=generator)
    readout, report = fit_task_readout(z, oracle, torch.arange(2000) // 10, steps=1500)
    assert report["val_task_accuracy"] > 0.95 and report["val_goal_error_m"] < 0.3, report
    assert report["val_episodes"] == 40
    per_task = report["val_per_task"]
    assert "goal_error_m" in per_task["turn_left"] and "goal_error_m" not in per_task["raise_arm"]
    assert (readout(z[:20])["task_logits"].argmax(-1) == tasks[:20]).float().mean() > 0.9
    with pytest.raises(ValueError, match="lengths"):
        fit_task_readout(z, oracle[:10], torch.arange(2000))


@pytest.fixture(scope="module")
def readout_system(make_tiny_brains) -> PhysiFlowSystem:
    from physiflow.modules.flow import MotionFlowMatcher, MotionGeneratorConfig

    intent, flow, tracker = make_tiny_brains(LATENT, odometry=True, ego_pitch_deg=EGO_PITCH_DEG,
                                             ego_fovy_deg=EGO_FOVY_DEG)
    torch.manual_seed(0)
    flow = MotionFlowMatcher(MotionGeneratorConfig(**{**flow.config.__dict__, "latent_dim": ORACLE_DIM}))
    readout = TaskReadout(TaskReadoutConfig(intent_dim=intent.config.fusion_dim + 4, hidden_dim=8,
                                            inputs=("feature", "odometry")))
    leverb = LatentVerbPolicy(LatentVerbConfig(latent_dim=LATENT, hidden=(32,)))
    return PhysiFlowSystem(intent=intent, tracker=tracker, flow=flow, flow_no_stage4=flow, readout=readout,
                           leverb=leverb)


def test_a_system_with_a_readout_plans_on_its_features_and_round_trips(readout_system, tmp_path):
    assert readout_system.hierarchy.latent_dim == ORACLE_DIM
    loaded = PhysiFlowSystem.load(readout_system.save(tmp_path / "system"))
    assert (tmp_path / "system" / "task_readout.safetensors").is_file()
    for system in (readout_system, loaded):
        policy = system.policy("physiflow", "kinematic")
        env = hierarchical_env(hierarchical_scene_env(mode="kinematic", from_pixels=True, image_size=32,
                                                      scene_task="turn_left", seed=1).base_env, policy)
        torch.manual_seed(0)
        td = env.rollout(6, policy)
        env.close()
        z = td["next", "hierarchy", "z_vl"]
        assert z.shape[-1] == ORACLE_DIM and torch.all(z[..., :NUM_TASKS].sum(-1) == 1)
    # the LeVERB-style baseline still reads z_vl itself
    leverb = loaded.policy("leverb", "physics")
    assert leverb.config.latent_dim == LATENT and loaded.policy("physiflow", "physics").config.latent_dim == ORACLE_DIM
    for inputs, width in ((("feature",), 32), (("z_vl", "odometry"), LATENT + 4)):
        with pytest.raises(ValueError, match=rf"reads 8 numbers of the intent's .*, which are {width}"):
            PhysiFlowSystem(intent=readout_system.intent, tracker=readout_system.tracker, flow=readout_system.flow,
                            readout=TaskReadout(TaskReadoutConfig(intent_dim=8, inputs=inputs)))
    with pytest.raises(ValueError, match="the intent's vision tower is 'siglip'"):
        TaskReadoutConfig(inputs=("keypoints",)).width_of(readout_system.intent)
    from physiflow.eval.planner import evaluate_planner

    with pytest.raises(ValueError, match="plans on a task readout"):
        evaluate_planner(readout_system, tmp_path / "planner")
    with pytest.raises(ValueError, match="inputs must be distinct names"):
        TaskReadoutConfig(inputs=("pixels",))


def test_the_no_curriculum_variant_of_a_readout_system_reads_its_intent_through_its_own_readout(readout_system):
    system = readout_system
    other = TaskReadout(system.readout.config)
    ablated = PhysiFlowSystem(intent=system.intent, tracker=system.tracker, flow=system.flow, readout=system.readout,
                              intent_no_curriculum=system.intent, readout_no_curriculum=other,
                              flow_no_curriculum=system.flow)
    for variant, readout in (("no_curriculum", other), ("physiflow", system.readout)):
        modules = list(ablated.policy(variant, "kinematic").modules())
        assert any(m is readout for m in modules)
        assert not any(m is ({other, system.readout} - {readout}).pop() for m in modules)
    with pytest.raises(ValueError, match="needs readout_no_curriculum"):
        PhysiFlowSystem(intent=system.intent, tracker=system.tracker, flow=system.flow, readout=system.readout,
                        intent_no_curriculum=system.intent, flow_no_curriculum=system.flow)
    with pytest.raises(ValueError, match="readout_no_curriculum reads intent_no_curriculum"):
        PhysiFlowSystem(intent=system.intent, tracker=system.tracker, flow=system.flow, readout=system.readout,
                        readout_no_curriculum=other)
    narrow = TaskReadout(TaskReadoutConfig(intent_dim=8, inputs=("feature", "odometry")))
    with pytest.raises(ValueError, match="readout_no_curriculum reads 8 numbers"):
        PhysiFlowSystem(intent=system.intent, tracker=system.tracker, flow=system.flow, readout=system.readout,
                        intent_no_curriculum=system.intent, readout_no_curriculum=narrow)


def test_closed_loop_samples_pair_what_the_intent_saw_with_the_goal_where_the_robot_was(readout_system):
    met = closed_loop_readout_samples(readout_system, tasks=("navigation_short", "turn_left"), episodes=1, seed=3,
                                      every=25, progress=False)
    z, oracle, episode = met["z"], met["oracle"], met["episode"]
    assert z.shape == (len(oracle), readout_system.readout.config.intent_dim) and set(episode.tolist()) == {0, 1}
    assert torch.all(oracle[episode == 0, task_id("navigation_short")] == 1)
    # the walk's goal is read where the robot is (it moves as the robot walks), the turn's where it started
    walk, turn = oracle[episode == 0][:, ORACLE_GOAL], oracle[episode == 1][:, ORACLE_GOAL]
    assert len(walk) > 2 and (walk[-1] - walk[0]).norm() > 0.05
    assert torch.equal(turn, turn[:1].expand_as(turn))
    with pytest.raises(ValueError, match="no readout"):
        closed_loop_readout_samples(PhysiFlowSystem(intent=readout_system.intent, tracker=readout_system.tracker,
                                                    flow=readout_system.flow), tasks=("turn_left",), episodes=1, seed=0)


def test_the_readout_example_builds_a_system_from_an_intent_a_dataset_and_an_oracle_flow(readout_system, load_example,
                                                                                         tmp_path):
    import json

    from physiflow.data.vla_dataset import VLADatasetConfig, generate_vla_dataset

    base = readout_system.save(tmp_path / "base")
    views = readout_system.intent.scene_views
    generate_vla_dataset(tmp_path / "data", VLADatasetConfig(episodes=2, image_size=views["image_size"],
                                                             ego_pitch_deg=views["ego_pitch_deg"],
                                                             ego_fovy_deg=views["ego_fovy_deg"], extra_time=0.0,
                                                             tasks=("turn_left", "raise_arm")), progress=False)
    example = load_example("train_readout_system")
    assert example.main(["--dataset", str(tmp_path / "data"), "--out", str(tmp_path / "out"), "--base", str(base),
                         "--flow", str(base / "flow.safetensors"), "--readout-steps", "5", "--inputs", "feature",
                         "odometry", "--intent", str(base / "intent_cvae.safetensors"), "--leverb-iterations", "1",
                         "--leverb-frames", "8", "--readout-dagger", "1", "--dagger-episodes", "1", "--dagger-tasks",
                         "turn_left"]) == 0
    system = PhysiFlowSystem.load(tmp_path / "out" / "system")
    assert system.readout is not None and system.hierarchy.latent_dim == ORACLE_DIM
    assert system.readout.config.goal_frame == "seen"
    # its own LeVERB-style baseline, on the intent's z_vl, trained by DAgger through its tracker
    assert system.leverb.config.latent_dim == system.intent.config.latent_dim
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["leverb_dagger"][0]["frames"] == 8
    dagger = report["readout_dagger"][0]
    assert dagger["samples_met"] > 0 and 0 <= dagger["closed_loop"]["task_accuracy"] <= 1
    assert dagger["refit"]["train_samples"] + dagger["refit"]["val_samples"] > dagger["samples_met"]
    assert 0 <= report["readout"]["val_task_accuracy"] <= 1 and report["readout"]["val_episodes"] == 1
    # the no_curriculum ablation: the base kept whole, its readout's settings fitted on the ablated intent
    assert example.main(["--dataset", str(tmp_path / "data"), "--out", str(tmp_path / "nc"), "--base", str(base),
                         "--readout-steps", "5", "--no-curriculum-intent", str(base / "intent_cvae.safetensors")]) == 0
    ablated = PhysiFlowSystem.load(tmp_path / "nc" / "system")
    assert ablated.available("no_curriculum", "physics") and ablated.flow_no_curriculum is ablated.flow
    assert ablated.readout_no_curriculum.config == readout_system.readout.config
    files = json.loads((tmp_path / "nc" / "system" / "system.json").read_text())["files"]
    assert files["flow_no_curriculum"] == files["flow"] == "flow.safetensors"
    assert not (tmp_path / "nc" / "system" / "flow_no_curriculum.safetensors").exists()
    nc_report = json.loads((tmp_path / "nc" / "report.json").read_text())
    assert nc_report["readout_no_curriculum"]["val_episodes"] == 1
    assert nc_report["readout_config"]["inputs"] == list(readout_system.readout.config.inputs)
    wrong = VLADatasetConfig(episodes=1, image_size=48, extra_time=0.0, tasks=("turn_left",))
    generate_vla_dataset(tmp_path / "wrong", wrong, progress=False)
    with pytest.raises(ValueError, match="views"):
        example.main(["--dataset", str(tmp_path / "wrong"), "--out", str(tmp_path / "out2"), "--base", str(base),
                      "--flow", str(base / "flow.safetensors")])


def test_oracle_stage4_samples_carry_the_oracle_features_and_the_frame_before_at_their_motion_and_frame():
    from physiflow.data.motion_chunks import STILL_START_KEPT, still_start_frames
    from physiflow.modules.chunking import frames_before
    from physiflow.modules.tracker import MotionTracker, TrackerConfig
    from physiflow.motion import synthesize
    from physiflow.trainers.readout import oracle_stage4_samples

    motions = [synthesize("turn_left", seed=0), synthesize("navigate_circle", seed=1)]
    torch.manual_seed(0)
    tracker = MotionTracker(TrackerConfig(student_dim=506, teacher_dim=755))  # untrained: its episodes end early
    samples = oracle_stage4_samples(tracker, motions, progress=True)
    assert len(samples) > 2 and set(samples["motion_index"].tolist()) == {0, 1}
    assert samples["z_vl"].shape[-1] == PROGRESS_ORACLE_DIM and samples["previous"].shape[1:] == (1, 38)
    for i in range(len(samples)):
        m, f = motions[int(samples["motion_index"][i])], int(samples["frame"][i])
        oracle = task_oracle(m.metadata["task"], m.metadata, m.clip.root_pos, m.clip.heading, progress=True)[f]
        torch.testing.assert_close(samples["z_vl"][i], torch.as_tensor(oracle, dtype=torch.float32))
        states = torch.as_tensor(m.clip.state, dtype=torch.float32)
        torch.testing.assert_close(samples["previous"][i], frames_before(states, torch.tensor([f]), 1)[0])
    still = oracle_stage4_samples(tracker, motions[:1], skip_still_start=True)
    first = still_start_frames(motions[0].clip.state) - STILL_START_KEPT
    assert first > 0 and int(still["frame"].min()) >= first
    assert still["z_vl"].shape[-1] == ORACLE_DIM
