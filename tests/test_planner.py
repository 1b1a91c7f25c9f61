"""The planner: the planning anchor, per-chunk latents in closed loop, the latent-sensitivity metric and
``eval planner`` on a tiny system."""

import json
import math

import pytest
import torch

from physiflow.modules.flow import MotionGeneratorConfig
from physiflow.modules.hierarchy import PLANNING_LEASH_M, HierarchyConfig, planning_anchor, rollout_chunks
from physiflow.robot.conventions import matrix_to_rot6d, rot6d_to_matrix


def _rotation(yaw: float, pitch: float) -> torch.Tensor:
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    rz = torch.tensor([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = torch.tensor([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    return rz @ ry


def _state(xyz, yaw, pitch, joints) -> torch.Tensor:
    return torch.cat([torch.tensor(xyz), matrix_to_rot6d(_rotation(yaw, pitch)[None])[0], joints])[None]


def test_the_reanchored_anchor_keeps_the_references_pose_at_the_robots_place_and_heading():
    torch.manual_seed(0)
    reference = _state([1.0, 2.0, 0.74], 0.3, 0.12, torch.rand(29))
    robot = _state([1.4, 1.7, 0.61], -0.9, -0.3, torch.rand(29))
    anchor = planning_anchor("reanchored", robot, reference)
    assert anchor[0, :2].tolist() == pytest.approx([1.4, 1.7])  # the robot's xy
    assert float(anchor[0, 2]) == pytest.approx(0.74)  # the reference's height
    assert torch.equal(anchor[0, 9:], reference[0, 9:])  # the reference's joints, not the robot's
    expected = _rotation(-0.9, 0.12)  # the robot's yaw, the reference's tilt
    assert torch.allclose(rot6d_to_matrix(anchor[:, 3:9])[0], expected, atol=1e-6)
    assert torch.equal(planning_anchor("robot", robot, reference), robot)
    assert torch.equal(planning_anchor("reference", robot, reference), reference)
    with pytest.raises(ValueError, match=r"unknown planning anchor 'nowhere'.*reanchored"):
        planning_anchor("nowhere", robot, reference)
    with pytest.raises(ValueError, match=r"planning anchors.*'nowhere'"):
        HierarchyConfig(condition_on="nowhere")


def test_the_leashed_anchor_is_the_reference_moved_to_within_the_leash_of_the_robot():
    torch.manual_seed(0)
    reference = _state([1.0, 2.0, 0.74], 0.3, 0.12, torch.rand(29))
    far, near = _state([1.4, 1.7, 0.61], -0.9, -0.3, torch.rand(29)), _state([1.05, 2.0, 0.7], 0.0, 0.0, torch.rand(29))
    anchor = planning_anchor("leashed", torch.cat([far, near]), torch.cat([reference, reference]))
    # 0.5 m behind: moved 0.35 m along the line toward the robot, to the leash's length from it
    assert anchor[0, :2].tolist() == pytest.approx([1.4 - 0.4 * 0.3, 1.7 + 0.3 * 0.3], abs=1e-6)
    assert float(torch.linalg.vector_norm(anchor[0, :2] - far[0, :2])) == pytest.approx(PLANNING_LEASH_M)
    assert torch.allclose(anchor[1], reference[0])  # within the leash: the reference itself
    assert torch.equal(anchor[0, 2:], reference[0, 2:])  # its height, orientation and joints throughout
    longer = planning_anchor("leashed", far, reference, leash_m=0.45)  # a longer leash: moved only 0.05 m
    assert float(torch.linalg.vector_norm(longer[0, :2] - far[0, :2])) == pytest.approx(0.45)
    with pytest.raises(ValueError, match="planning_leash_m must be > 0"):
        HierarchyConfig(planning_leash_m=0.0)


def test_each_chunk_is_planned_with_its_own_latent():
    seen = []

    def step_by_latent(z, state):
        seen.append(z[:, 0].clone())
        chunk = state[:, None].repeat(1, 10, 1)
        chunk[..., 0] += z[:, :1] * torch.arange(1, 11)  # x advances by z per frame
        return chunk

    start = torch.zeros(2, 38)
    start[:, 3], start[:, 7] = 1.0, 1.0  # identity rotation (6D)
    z = torch.tensor([[[1.0], [2.0], [3.0]], [[0.0], [0.5], [0.0]]])
    frames = rollout_chunks(step_by_latent, start, z, chunks=3)
    assert [s.tolist() for s in seen] == [[1.0, 0.0], [2.0, 0.5], [3.0, 0.0]]
    assert frames[0, :, 0].tolist() == pytest.approx([1, 2, 3, 4, 5, 7, 9, 11, 13, 15, 18, 21, 24, 27, 30])
    with pytest.raises(ValueError, match=r"z: expected \[2, D\] or \[2, 3, D\]"):
        rollout_chunks(step_by_latent, start, z[:, :2], chunks=3)


class _ConstantVelocityPlusLatent:
    """A motion-context generator: each chunk continues the velocity of the frame before its state (``previous``)
    and adds ``z[:, 0]`` m per frame to it along x (heading frame)."""

    config = MotionGeneratorConfig(context_frames=1)

    def __call__(self, z, state, previous):
        step = (state[:, 0] - previous[:, 0, 0]) + z[:, 0]  # [B] m per frame
        chunk = state[:, None].repeat(1, 10, 1)
        chunk[..., 0] = state[:, None, 0] + step[:, None] * torch.arange(1, 11)
        return chunk


def test_a_motion_context_planner_reads_the_frame_before_its_anchor_through_the_hierarchy():
    start = torch.cat([torch.zeros(1, 3), torch.tensor([[1.0, 0, 0, 0, 1, 0]]), torch.zeros(1, 29)], -1)
    start[:, 2] = 0.79
    frames = rollout_chunks(_ConstantVelocityPlusLatent(), start, torch.full((1, 256), 0.1), chunks=3)
    # from rest (the frame before the first anchor is the start itself) 0.1 m/frame, then 0.2, then 0.3
    expected = [0.1 * k for k in range(1, 6)] + [0.5 + 0.2 * k for k in range(1, 6)] + [1.5 + 0.3 * k
                                                                                        for k in range(1, 6)]
    assert frames[0, :, 0].tolist() == pytest.approx(expected, abs=1e-5)


def test_a_motion_context_planner_keeps_its_velocity_when_the_latent_is_read_before_every_chunk():
    """A latent function (the oracle harness's intent) runs in the same hierarchy: the frame before each anchor is
    the last executed one, not the chunk's start state again (which would read as a robot at rest)."""
    start = torch.cat([torch.zeros(1, 3), torch.tensor([[1.0, 0, 0, 0, 1, 0]]), torch.zeros(1, 29)], -1)
    start[:, 2] = 0.79
    chunks = []

    def latent_of(state, chunk):
        chunks.append(chunk)
        return torch.full((1, 256), 0.1)

    read = rollout_chunks(_ConstantVelocityPlusLatent(), start, latent_of, chunks=3)
    fixed = rollout_chunks(_ConstantVelocityPlusLatent(), start, torch.full((1, 256), 0.1), chunks=3)
    assert chunks == [0, 1, 2]
    torch.testing.assert_close(read, fixed)
    assert read[0, -1, 0].item() == pytest.approx(3.0, abs=1e-5)  # 0.1, then 0.2, then 0.3 m per frame


def test_the_frame_before_the_anchor_moves_with_the_anchor():
    from physiflow.modules.chunking import world_to_frame
    from physiflow.modules.hierarchy import anchor_previous

    torch.manual_seed(0)
    reference = _state([1.0, 2.0, 0.74], 0.3, 0.12, torch.rand(29))
    previous = _state([0.98, 1.99, 0.75], 0.28, 0.1, torch.rand(29))
    robot = _state([1.4, 1.7, 0.61], -0.9, -0.3, torch.rand(29))
    torch.testing.assert_close(anchor_previous(previous, reference, reference), previous, atol=1e-5, rtol=0)
    anchor = planning_anchor("reanchored", robot, reference)
    moved = anchor_previous(previous, reference, anchor)
    torch.testing.assert_close(world_to_frame(moved[:, None], anchor), world_to_frame(previous[:, None], reference),
                               atol=1e-5, rtol=0)  # the same frame relative to its anchor as to the reference


class _Generator:
    """A one-chunk generator: ``state + gain * z`` on every frame (gain 0 ignores its latent)."""

    def __init__(self, gain: float):
        self.gain = gain

    def sample(self, z, state, previous=None):
        return (state + self.gain * z)[:, None].repeat(1, 10, 1) + 0.01 * torch.randn(len(z), 10, 38)

    __call__ = sample  # its 50 Hz chunk is its tokens (consecutive frames)


def test_latent_sensitivity_is_one_for_a_planner_that_ignores_its_latent_and_more_for_one_that_copies_it():
    from physiflow.eval.planner import z_sensitivity

    torch.manual_seed(0)
    states, z = torch.randn(64, 38), torch.randn(64, 38)
    motion, mask = (states + z)[:, None].repeat(1, 10, 1), torch.ones(64, 10)
    assert z_sensitivity(_Generator(0.0), states, motion, mask, z) == pytest.approx(1.0, abs=0.02)
    assert z_sensitivity(_Generator(1.0), states, motion, mask, z) > 3.0


@pytest.fixture(scope="module")
def tiny_system_folder(tmp_path_factory, make_tiny_brains):
    from physiflow.modules.system import PhysiFlowSystem

    intent, flow, tracker = make_tiny_brains()
    folder = tmp_path_factory.mktemp("planner") / "system"
    return PhysiFlowSystem(intent=intent, tracker=tracker, flow=flow).save(folder)


def test_eval_planner_reports_the_ceilings_and_the_latent_figures(tiny_system_folder, tmp_path, capsys):
    from physiflow.eval.__main__ import main

    out = tmp_path / "planner.json"
    assert main(["planner", "--system", str(tiny_system_folder), "--episodes", "2", "--tasks", "locomotion",
                 "raise_arm", "--workers", "1", "--out", str(tmp_path / "data"), "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    for key in ("ceiling_posterior", "ceiling_prior", "ceiling_posterior_min", "z_sensitivity", "z_follow"):
        assert isinstance(result[key], float), key
    assert set(result["ceiling_posterior_per_task"]) == {"locomotion", "raise_arm"}
    assert 0.0 <= result["ceiling_posterior_min"] <= result["ceiling_posterior"] <= 1.0
    assert len(result["episodes_prior"]) == 2 and result["z_sensitivity"] > 0
    assert 0.0 <= result["posterior_penetrating_frames"] <= 1.0 and result["posterior_max_stance_slide_m"] >= 0.0
    assert result["posterior_jerk_p99"] >= 0.0
    assert "ceiling_posterior" in capsys.readouterr().out


def test_a_strided_planner_runs_through_the_hierarchy_and_the_planner_evaluation(make_tiny_brains, tmp_path):
    import dataclasses

    from physiflow.eval.__main__ import main
    from physiflow.modules.flow import MotionFlowMatcher
    from physiflow.modules.system import PhysiFlowSystem
    from physiflow.trainers.system import SystemTrainingConfig, plot_training

    intent, flow, tracker = make_tiny_brains()
    flow = MotionFlowMatcher(dataclasses.replace(flow.config, frame_stride=5))  # 10 tokens, 1 s planned
    folder = PhysiFlowSystem(intent=intent, tracker=tracker, flow=flow).save(tmp_path / "system")
    system = PhysiFlowSystem.load(folder)
    assert system.hierarchy.horizon == 50 and system.flow.config.frame_stride == 5  # a plan holds the 50 Hz chunk
    out = tmp_path / "planner.json"
    assert main(["planner", "--system", str(folder), "--episodes", "1", "--tasks", "turn_left", "--workers", "1",
                 "--out", str(tmp_path / "data"), "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["horizon"] == 50 and result["z_sensitivity"] > 0 and math.isfinite(result["z_follow"])
    with pytest.raises(ValueError, match="flow_frame_stride=5 needs finetune_steps=0"):
        SystemTrainingConfig(flow_frame_stride=5)
    SystemTrainingConfig(flow_frame_stride=5, finetune_steps=0)
    plot_training({"flow_curve": [1.0, 0.5]}, tmp_path / "training.png")  # no stage 4 (finetune_steps=0)
    assert (tmp_path / "training.png").stat().st_size > 0


def test_eval_planner_refuses_bad_input_before_any_work(tiny_system_folder, tmp_path, capsys):
    from physiflow.eval.__main__ import main

    no_flow = tmp_path / "no_flow"
    no_flow.mkdir()
    payload = json.loads((tiny_system_folder / "system.json").read_text())
    payload["files"].pop("flow")
    (no_flow / "system.json").write_text(json.dumps(payload))
    for args, message in ((["--system", str(no_flow)], "has no flow model"),
                          (["--episodes", "0"], "--episodes: must be > 0"),
                          (["--tasks", "dance"], "--tasks: unknown ['dance']")):
        with pytest.raises(SystemExit) as exit_info:
            main(["planner", *args, "--json", str(tmp_path / "x.json")])
        assert exit_info.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "x.json").exists()


class _StubIntent:
    """An intent whose decoder reads the latent itself as the chunk's change (five equal increments)."""

    def encode(self, *inputs):
        return None, None

    def decode(self, z, text):
        return (z / 5)[:, None].repeat(1, 10, 1)

    def destandardize(self, x):
        return x


def test_latent_following_is_zero_for_a_planner_that_ignores_its_latent_and_one_for_one_that_follows_it():
    from tensordict import TensorDict

    from physiflow.eval.planner import z_follow
    from physiflow.losses.intent import CVAECurriculumLoss

    torch.manual_seed(0)
    keys = CVAECurriculumLoss.default_keys()
    samples = TensorDict({k: torch.zeros(64, 1) for k in (keys.ego, keys.exo, keys.input_ids, keys.attention_mask)},
                         batch_size=[64])
    states, z = torch.randn(64, 38), torch.randn(64, 38)
    ignoring = z_follow(_Generator(0.0), _StubIntent(), samples, states, z, execute=5)
    following = z_follow(_Generator(1.0), _StubIntent(), samples, states, z, execute=5)
    assert abs(ignoring) < 0.1 and following > 0.99


def test_stage3_trains_a_guided_flow_on_dropped_latents_and_refuses_bad_shares():
    from physiflow.data.motion_chunks import motion_chunk_dataset
    from physiflow.motion import synthesize
    from physiflow.trainers.system import SystemTrainingConfig, train_flow_stage

    data = motion_chunk_dataset([synthesize("turn_left", seed=0)], stride=5)
    flow, curve = train_flow_stage(data, SystemTrainingConfig(flow_steps=2, batch_size=4, flow_guidance=2.0,
                                                              flow_latent_dropout=0.3), None)
    assert flow.config.guidance_scale == 2.0 and len(curve) == 2
    with pytest.raises(ValueError, match="flow_latent_dropout"):
        SystemTrainingConfig(flow_latent_dropout=1.2)
    with pytest.raises(ValueError, match="flow_guidance"):
        SystemTrainingConfig(flow_guidance=-0.5)


def test_the_oracle_example_trains_and_judges_the_planner_with_a_perfect_intent(load_example, tmp_path):

    example = load_example("planner_oracle")
    assert example.main(["--out", str(tmp_path), "--seeds", "1", "--held-out", "1", "--steps", "2",
                         "--guidance", "1", "2", "--goal-error", "0.5"]) == 0
    rows = json.loads((tmp_path / "planner_oracle.json").read_text())["rows"]
    assert set(rows) == {"ground_truth", "oracle_feedback_w1", "oracle_frozen_w1", "oracle_feedback_w2",
                         "oracle_frozen_w2", "oracle_feedback_goal0.5m_w1", "oracle_feedback_goal0.5m_w2"}
    assert rows["ground_truth"]["success"] == 1.0  # the synthesizer's motions pass their own predicates
    for name in set(rows) - {"ground_truth"}:
        assert 0.0 <= rows[name]["success"] <= 1.0 and rows[name]["z_sensitivity"] > 0
        assert len(rows[name]["records"]) == 9
    assert (tmp_path / "oracle_flow.safetensors").is_file() and (tmp_path / "planner_oracle.md").is_file()


def test_the_oracle_example_takes_the_session_23_levers(load_example, tmp_path):
    """``--latent-on-motion --latent-noise --circle-wobble --approach-miss`` at a tiny size: the flow is built
    with the latent on its motion tokens and the run is judged (seed 1 of 2 gets the synthesizer options)."""

    from physiflow.modules.flow import MotionFlowMatcher

    example = load_example("planner_oracle")
    assert example.main(["--out", str(tmp_path), "--seeds", "2", "--held-out", "1", "--steps", "2",
                         "--latent-on-motion", "--latent-noise", "0.05", "--circle-wobble", "0.25",
                         "--approach-miss", "0.3", "--skip-still-start"]) == 0
    assert MotionFlowMatcher.load(tmp_path / "oracle_flow.safetensors").config.latent_on_motion
    report = json.loads((tmp_path / "planner_oracle.json").read_text())
    assert report["command"]["approach_miss"] == 0.3 and report["command"]["circle_wobble"] == 0.25
    assert report["command"]["skip_still_start"]
    assert len(report["rows"]["oracle_feedback_w1"]["records"]) == 9
    assert all(r["longest_pause_s"] >= 0 and r["start_delay_s"] >= 0
               for r in report["rows"]["oracle_feedback_w1"]["records"])
    assert "longest pause (s)" in (tmp_path / "planner_oracle.md").read_text()


def test_the_oracle_experiment_fine_tunes_a_flow_through_the_frozen_tracker_and_judges_the_result(load_example,
                                                                                                   tmp_path):
    """``--stage4-steps``: stage 4 on the tracker's rollouts of the training motions, on a saved flow; the
    fine-tuned flow is saved and evaluated, and its weights moved."""
    from physiflow.modules.flow import MotionFlowMatcher
    from physiflow.modules.tracker import MotionTracker, TrackerConfig
    from physiflow.trainers.system import SystemTrainingConfig

    example = load_example("planner_oracle")
    assert example.main(["--out", str(tmp_path / "s3"), "--seeds", "1", "--held-out", "1", "--steps", "2",
                         "--context-frames", "1", "--context-dropout", "0.5"]) == 0
    assert json.loads((tmp_path / "s3" / "planner_oracle.json").read_text())["command"]["context_dropout"] == 0.5
    torch.manual_seed(0)
    tracker = MotionTracker(TrackerConfig(student_dim=506, teacher_dim=755)).save(tmp_path / "tracker.safetensors")
    stage3 = tmp_path / "s3" / "oracle_flow.safetensors"
    assert example.main(["--out", str(tmp_path / "s4"), "--flow", str(stage3), "--held-out", "1",
                         "--stage4-steps", "2", "--stage4-seeds", "1", "--tracker", str(tracker),
                         "--stage4-tracking-weight", "300",
                         "--batch-size", "4"]) == 0
    before = MotionFlowMatcher.load(stage3)
    after = MotionFlowMatcher.load(tmp_path / "s4" / "oracle_flow_stage4.safetensors")
    assert after.config.context_frames == 1
    assert any(not torch.equal(a, b) for a, b in zip(before.parameters(), after.parameters(), strict=True))
    assert (tmp_path / "s4" / "logs").is_dir() and (tmp_path / "s4" / "planner_oracle.json").is_file()
    with pytest.raises(SystemExit):
        example.main(["--out", str(tmp_path / "bad"), "--flow", str(stage3), "--stage4-steps", "-1"])
    with pytest.raises(ValueError, match="finetune_tracking_weight must be >= 0"):
        SystemTrainingConfig(finetune_tracking_weight=-1.0)


def test_the_chunks_without_the_still_start_begin_where_each_motion_sets_off():
    """``skip_still_start``: no window starts more than ``STILL_START_KEPT`` frames before a motion's first move,
    and the windows after it are the full dataset's."""
    from physiflow.data.motion_chunks import STILL_START_KEPT, motion_chunk_dataset, still_start_frames
    from physiflow.motion import synthesize

    motions = [synthesize("navigate_sit", seed=1), synthesize("navigate_sit", seed=2, resume=True),
               synthesize("stand_up", seed=1)]
    full = motion_chunk_dataset(motions, stride=1, oracle=True)
    kept = motion_chunk_dataset(motions, stride=1, oracle=True, skip_still_start=True)
    for episode, motion in enumerate(motions):
        still = still_start_frames(motion.clip.state)
        assert still > STILL_START_KEPT  # every motion opens with a standstill
        assert not (abs(motion.clip.state[still] - motion.clip.state[0]) < 1e-4).all()
        mine, theirs = (d["state_world"][d["episode"] == episode] for d in (kept, full))
        assert len(theirs) - len(mine) == still - STILL_START_KEPT
        torch.testing.assert_close(mine, theirs[still - STILL_START_KEPT:])


def test_the_pauses_of_a_trajectory_in_closed_form():
    """Still 0.5 s, a 1 s walk, still 1.2 s, a 1 s turn in place, still 0.4 s, sitting down 0.5 s, then seated
    2 s: it sets off after 0.5 s and its longest pause between moves is the 1.2 s before the turn (the seated end
    does not count)."""
    import numpy as np

    from physiflow.eval.planner import root_pauses
    from physiflow.motion.clip import MotionClip

    fps, parts = 50, [(0.5, 0, 0, 0), (1.0, 1, 0, 0), (1.2, 0, 0, 0), (1.0, 0, 1, 0), (0.4, 0, 0, 0),
                      (0.5, 0, 0, 1), (2.0, 0, 0, 0)]
    x, yaw, z = [0.0], [0.0], [0.8]
    for seconds, walks, turns, sits in parts:
        for _ in range(round(seconds * fps)):
            x.append(x[-1] + 0.6 * walks / fps)
            yaw.append(yaw[-1] + math.pi / 2 * turns / fps)
            z.append(z[-1] - 0.3 * sits / fps)
    x, yaw, z = (np.array(v) for v in (x, yaw, z))
    root_pos = np.stack([x, np.zeros_like(x), z], axis=1)
    root_quat = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], axis=1)
    joints = np.zeros((len(x), 29))
    pauses = root_pauses(MotionClip(fps, root_pos, root_quat, joints))
    assert pauses["start_delay_s"] == pytest.approx(0.5)
    assert pauses["longest_pause_s"] == pytest.approx(1.2)
    still = MotionClip(fps, root_pos[:10] * 0 + root_pos[:1], root_quat[:10] * 0 + root_quat[:1], joints[:10])
    assert root_pauses(still) == {"start_delay_s": 9 / fps, "longest_pause_s": 0.0}


def test_the_odometry_one_state_at_a_time_is_the_trajectorys_and_counts_whole_turns():
    from physiflow.modules.chunking import odometry, odometry_step

    yaw = torch.linspace(0.0, 7.0, 30)  # more than a whole turn, in steps less than pi
    states = torch.cat([_state([0.5 * math.cos(float(y)), 0.3 * float(y), 0.7], float(y), 0.0, torch.zeros(29))
                        for y in yaw])
    times = torch.arange(30, dtype=torch.float32) * 0.1
    whole = odometry(states, times)
    turned = torch.zeros(1)
    for t in range(30):
        step = odometry_step(states[:1], turned, states[t : t + 1], times[t : t + 1])
        torch.testing.assert_close(step[0], whole[t], atol=1e-5, rtol=0)
        turned = step[:, 2]
    assert float(turned) == pytest.approx(7.0, abs=1e-5)
    with pytest.raises(ValueError, match=r"odometry_step: expected origin and state \[B, 38\]"):
        odometry_step(states[:1], torch.zeros(2), states[:1], times[:1])


def _anchor_odometry_policy(source: str, seen: list):
    """A hierarchy whose intent records the odometry it reads and whose planner turns in place, 0.05 rad a frame."""
    from tensordict.nn import TensorDictModule

    from physiflow.modules.chunking import heading_to_world
    from physiflow.modules.hierarchy import ANCHOR, CHUNK, TARGET, Z_VL, HierarchicalPolicy

    def intent(odometry):
        seen.append(odometry.clone())
        return torch.zeros(len(odometry), 8)

    def turn_in_place(z, anchor):
        frames = torch.cat([_state([0.0, 0.0, 0.7], 0.05 * (k + 1), 0.0, anchor[0, 9:]) for k in range(10)])
        return heading_to_world(frames[None].expand(len(anchor), -1, -1), anchor)

    config = HierarchyConfig(latent_dim=8, odometry=source)
    return HierarchicalPolicy(
        intent=TensorDictModule(intent, in_keys=[config.odometry_key], out_keys=[Z_VL]),
        planner=TensorDictModule(turn_in_place, in_keys=[Z_VL, ANCHOR], out_keys=[CHUNK]),
        controller=TensorDictModule(lambda target: torch.zeros(len(target), 29), in_keys=[TARGET],
                                    out_keys=["action"]), config=config)


def test_with_the_anchors_odometry_the_intent_reads_the_turn_its_plans_made_while_the_robot_lags():
    from tensordict import TensorDict

    robot = _state([0.2, -0.1, 0.7], 0.4, 0.0, torch.zeros(29))  # a tracker that does not follow at all
    for source in ("anchor", "robot"):
        seen: list = []
        policy = _anchor_odometry_policy(source, seen)
        td = TensorDict({"is_init": torch.ones(1, 1, dtype=torch.bool)}, batch_size=[1])
        for step in range(80):
            measured = torch.tensor([[0.0, 0.0, 0.0, 0.02 * step]])  # the env's odometry: the robot stays put
            td.update({("observation", "state"): robot, ("observation", "odometry"): measured})
            policy(td)
            td = td["next"].select("hierarchy").update({"is_init": torch.zeros(1, 1, dtype=torch.bool)})
        turned = torch.cat(seen)[:, 2]
        if source == "anchor":  # each plan starts from the reference, 5 frames of 0.05 rad past the last
            assert turned.tolist() == pytest.approx([0.25 * k for k in range(16)], abs=1e-4)  # past pi, unwrapped
            torch.testing.assert_close(torch.cat(seen)[:, :2], torch.zeros(16, 2), atol=1e-5, rtol=0)
        else:
            assert turned.abs().max() == 0
        assert torch.cat(seen)[:, 3].tolist() == pytest.approx([0.1 * k for k in range(16)])  # the env's time


def test_the_anchors_odometry_needs_a_planner_and_an_intent_that_reads_it():
    from tensordict.nn import TensorDictModule

    from physiflow.data.motion_chunks import task_latents
    from physiflow.modules.hierarchy import TARGET, HierarchicalPolicy, TaskIntent

    with pytest.raises(ValueError, match=r"odometry sources.*'imu'"):
        HierarchyConfig(odometry="imu")
    controller = TensorDictModule(lambda t: t, in_keys=[TARGET], out_keys=["action"])
    with pytest.raises(ValueError, match=r"odometry='anchor'.*needs a planner and an intent that reads"):
        HierarchicalPolicy(intent=TaskIntent(task_latents()), planner=None, controller=controller,
                           config=HierarchyConfig(odometry="anchor"))
