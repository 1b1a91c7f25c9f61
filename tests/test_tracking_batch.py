"""The batched tracking task: equal to per-env dm_control envs, named reward terms, 200 Hz training physics."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from physiflow.envs import REWARD_TERMS, DomainRandomization, TrackingRewards, make_dm_env, make_env
from physiflow.envs.tracking import reward_terms
from physiflow.motion import synthesize


@pytest.fixture(scope="module")
def clips():
    return [synthesize("raise_arm", seed=0).clip.slice(0, 60), synthesize("turn_left", seed=1).clip]


def test_batched_outputs_equal_separate_dm_envs_with_resets(clips):
    """100 steps with training randomisation (pushes, noise, delays): each env of the batch gives what its own
    dm_control env gives, in float64, through episode ends and the partial resets that follow them."""
    cfg = {"motions": clips, "adaptive_sampling": False, "timestep": 0.005,
           "randomization": DomainRandomization(push_interval_s=(0.2, 0.4))}
    env = make_env("tracking", num_envs=3, seed=5, **cfg)
    singles = [make_dm_env("tracking", seed=5 + i, **cfg) for i in range(3)]
    td = env.reset()
    for i, dm in enumerate(singles):
        first = dm.reset().observation["teacher"]
        np.testing.assert_allclose(env.last_outputs.observation["teacher"][i].numpy(), first, rtol=0, atol=1e-6)
    generator, ends, partial = torch.Generator().manual_seed(0), 0, 0
    for _ in range(100):
        action = 2.0 * torch.randn(3, 29, generator=generator)
        out, td = env.step_and_maybe_reset(td.set("action", action))
        stepped = env.last_outputs if not out["next", "done"].any() else None
        done = out["next", "done"].reshape(-1)
        for i, dm in enumerate(singles):
            step = dm.step(action[i].double().numpy())
            expected = step.observation["teacher"]
            np.testing.assert_allclose(out["next", "observation", "teacher"][i].numpy(), expected, rtol=1e-5, atol=1e-4)
            assert float(out["next", "reward"][i]) == pytest.approx(step.reward, rel=1e-6, abs=1e-6)
            assert bool(done[i]) == step.last()
            if stepped is not None:
                np.testing.assert_allclose(stepped.observation["teacher"][i].numpy(), expected, rtol=0, atol=1e-6)
            if step.last():
                ends += 1
                partial += int(not done.all())
                assert bool(out["next", "terminated"][i]) == (step.discount == 0.0)
                first = dm.reset().observation["teacher"]
                np.testing.assert_allclose(td["observation", "teacher"][i].numpy(), first, rtol=1e-5, atol=1e-4)
    assert ends > 0 and partial > 0  # random actions topple the robot: episode ends and partial resets were covered


def test_reward_terms_are_named_and_sum_to_the_reward(clips):
    env = make_env("tracking", num_envs=2, motions=clips, seed=1)
    out = env.rand_step(env.reset())["next"]
    names = [f.name for f in dataclasses.fields(TrackingRewards)]
    assert sorted(REWARD_TERMS) == sorted(names)
    assert sorted(out["reward_terms"].keys()) == sorted(names)
    total = sum(out["reward_terms", name] for name in names)
    torch.testing.assert_close(total, out["reward"], rtol=1e-5, atol=1e-5)


def _quantities(**overrides):
    """A batch of one at zero error (every kernel 1, every penalty 0), with ``overrides``."""
    q = {"joint_diff": torch.zeros(1, 29), "body_local": torch.zeros(1, 14, 3), "ref_body_local": torch.zeros(1, 14, 3),
         "height_error": torch.zeros(1), "tilt": torch.zeros(1), "yaw_error": torch.zeros(1),
         "lin_vel_error": torch.zeros(1, 3), "ang_vel_error": torch.zeros(1, 3), "last_action": torch.zeros(1, 29),
         "previous_action": torch.zeros(1, 29), "joints": torch.zeros(1, 29), "soft_low": -torch.ones(29),
         "soft_high": torch.ones(29), "feet_vel": torch.zeros(1, 2, 2), "feet_height": torch.zeros(1, 2),
         "anchor_pos_error": torch.zeros(1), "anchor_ori_error": torch.zeros(1)}
    q.update(overrides)
    return q


@pytest.mark.parametrize(("term", "overrides", "expected"), [
    ("joint_pos", {"joint_diff": torch.full((1, 29), 0.3)}, 0.5 * math.exp(-1.0)),  # RMS 0.3 = width
    ("body_pos", {"body_local": torch.tensor([[[0.1, 0.0, 0.0]] * 7 + [[0.0] * 3] * 7])}, math.exp(-0.5)),
    ("root_height", {"height_error": torch.tensor([0.1])}, 0.5 * math.exp(-4.0)),
    ("root_orientation", {"tilt": torch.tensor([0.3])}, 0.5 * math.exp(-1.0)),
    ("root_yaw", {"yaw_error": torch.tensor([0.2])}, 0.5 * math.exp(-0.25)),
    ("root_lin_vel", {"lin_vel_error": torch.tensor([[0.3, 0.4, 0.0]])}, 0.5 * math.exp(-1.0)),
    ("root_ang_vel", {"ang_vel_error": torch.tensor([[0.0, 0.0, 3.0]])}, 0.25 * math.exp(-4.0)),
    ("anchor_pos", {"anchor_pos_error": torch.tensor([0.3])}, 0.5 * math.exp(-1.0)),  # 0.3 m = width
    ("anchor_ori", {"anchor_ori_error": torch.tensor([0.2])}, 0.5 * math.exp(-0.25)),
    ("action_rate", {"last_action": torch.cat([torch.full((1, 1), 2.0), torch.zeros(1, 28)], dim=1)}, -0.02 * 4.0),
    ("joint_limit", {"joints": torch.cat([torch.tensor([[1.5, -1.25]]), torch.zeros(1, 27)], dim=1)}, -1.0 * 0.75),
    ("foot_slip", {"feet_vel": torch.tensor([[[0.3, 0.4], [1.0, 0.0]]]), "feet_height": torch.tensor([[0.05, 0.2]])},
     -0.1 * 0.25),  # only the foot on the ground (below 6 cm) slips
])  # fmt: skip
def test_each_reward_term_against_a_hand_computed_case(term, overrides, expected):
    rewards = TrackingRewards()
    at_zero = reward_terms(_quantities(), rewards)
    terms = reward_terms(_quantities(**overrides), rewards)
    assert float(terms[term]) == pytest.approx(expected, rel=1e-6)
    for name, value in terms.items():
        if name != term:
            assert float(value) == pytest.approx(float(at_zero[name]))


def test_200hz_training_default_stands_and_tracks_a_walk():
    """At the trainer's default physics rate (200 Hz), zero residuals stand 10 s on a standing clip and
    follow a synthesized walk without falling."""
    from physiflow.motion.clip import MotionClip
    from physiflow.trainers.tracker import TrackerTrainConfig

    timestep = TrackerTrainConfig().timestep
    assert timestep == pytest.approx(0.005)
    walk = synthesize("locomotion", seed=0).clip
    first = walk.qpos[:1].repeat(501, axis=0)
    stand = MotionClip(50.0, first[:, :3], first[:, 3:7], first[:, 7:], name="stand")
    for clip, steps in ((stand, 500), (walk, 100)):
        env = make_dm_env("tracking", motions=[clip], timestep=timestep, random_start=False,
                          randomization=DomainRandomization(push_velocity=0.0, observation_noise=0.0))
        ts = env.reset()
        errors = []
        for _ in range(steps):
            ts = env.step(np.zeros(29))
            errors.append(ts.observation["metrics"][1])
            assert ts.discount != 0.0, f"{clip.name}: fell at 200 Hz"
        assert np.mean(errors) < 0.08, clip.name


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"num_envs": 0}, "num_envs must be a positive integer"),
    ({"num_envs": -2}, "num_envs must be a positive integer"),
    ({"timestep": 0.0}, "timestep must be positive"),
    ({"timestep": -0.001}, "timestep must be positive"),
    ({"control_dt": 0.0}, "control_dt must be positive"),
    ({"control_dt": 0.0205}, "must be a multiple of timestep"),
    ({"history": 0}, "history must be positive"),
])  # fmt: skip
def test_impossible_configurations_are_refused_by_name(clips, kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_env("tracking", motions=clips, **kwargs)


def test_anchor_error_from_states_equals_the_envs(clips):
    """The controller's and stage 4's anchor error (forward kinematics of 38-d states) is the env's (MuJoCo's
    body poses), so a tracker sees the same input in training and deployment."""
    from physiflow.envs import NO_RANDOMIZATION
    from physiflow.envs.tracking import state_anchor_error, student_layout
    from physiflow.robot.conventions import pack_state
    from physiflow.robot.kinematics import TorchForwardKinematics

    env = make_dm_env("tracking", motions=[clips[1]], randomization=NO_RANDOMIZATION, random_start=False)
    ts = env.reset()
    part = student_layout(env.task.config)["anchor"]
    np.testing.assert_allclose(ts.observation["student"][part], [0, 0, 0, 1, 0, 0, 0, 1, 0], atol=1e-9)
    for _ in range(30):
        ts = env.step(0.5 * np.ones(29))  # drift away from the reference
    qpos = torch.as_tensor(env.physics.data.qpos[:36].copy())[None]
    reference = torch.as_tensor(env.task.reference.qpos[env.task.frame])[None]

    def state(q):
        return pack_state(q[:, :3], q[:, 3:7], q[:, 7:])

    ours = state_anchor_error(state(qpos), state(reference), "pose", TorchForwardKinematics())
    assert np.abs(ts.observation["student"][part]).max() > 1e-3
    np.testing.assert_allclose(ours[0].numpy(), ts.observation["student"][part], atol=1e-6)


def test_episodes_hold_the_last_frame_and_start_perturbed(clips):
    from physiflow.envs.tracking import BEYONDMIMIC_START_NOISE

    clip = clips[0]
    plain = make_dm_env("tracking", motions=[clip], random_start=False)
    held = make_dm_env("tracking", motions=[clip], random_start=False, hold_seconds=1.0,
                       start_noise=BEYONDMIMIC_START_NOISE)
    first_plain, first_held = plain.reset(), held.reset()
    assert len(held.task.reference) == len(plain.task.reference) + 50  # 1 s at 50 Hz
    assert not np.allclose(held.physics.data.qpos[:36], plain.physics.data.qpos[:36])  # perturbed start
    np.testing.assert_allclose(held.task.reference.qpos[-50:], np.repeat(clip.qpos[-1:], 50, axis=0))
    assert first_plain.observation["student"].shape == first_held.observation["student"].shape


def test_dm_specs_are_available_before_reset(clips):
    """dm_env tooling (acme's make_environment_spec) asks for specs before the first reset."""
    env = make_dm_env("tracking", motions=clips)
    spec = env.observation_spec()
    assert spec["student"].shape == (515,) and spec["teacher"].shape == (764,)
    first = env.reset().observation
    assert {k: v.shape for k, v in first.items()} == {k: v.shape for k, v in spec.items()}


def test_actions_have_bounds_and_out_of_range_ones_are_clipped_and_flagged(clips):
    """Both specs carry the documented range (TorchRL's TanhNormal scales to it); an action outside it is
    clipped into it and the step says so."""
    env = make_env("tracking", motions=clips, num_envs=2, randomization=DomainRandomization(push_velocity=0.0))
    low, high = env.action_spec.space.low, env.action_spec.space.high
    torch.testing.assert_close(high[0], torch.full((29,), 4.0))  # 1 rad of residual at the 0.25 scale
    torch.testing.assert_close(low, -high)
    td = env.reset()
    action = torch.zeros(2, 29)
    action[1, 3] = 1e6
    out = env.step(td.set("action", action))["next"]
    assert out["action_clipped"].reshape(-1).tolist() == [False, True]
    assert torch.isfinite(out["observation", "student"]).all() and out["reward"].abs().max() < 100
    dm = make_dm_env("tracking", motions=clips)
    spec = dm.action_spec()
    np.testing.assert_allclose(spec.maximum, high[0].numpy())
    dm.reset()
    assert not dm.step(np.zeros(29)).observation["action_clipped"][0]
    assert dm.step(np.full(29, 1e6)).observation["action_clipped"][0]
    scene = make_env("scene", num_envs=1, scene_task="raise_arm")  # absolute targets: joint ranges + 0.1 rad
    joint_range = dm.physics.model.ptr.jnt_range[1:]
    np.testing.assert_allclose(scene.action_spec.space.low[0].numpy(), joint_range[:, 0] - 0.1, atol=1e-6)


def test_chosen_clips_and_partial_steps(clips):
    """A reset can name each env's clip ("clip_id", from its first frame); a "_step" mask steps only some envs."""
    from tensordict import TensorDict

    env = make_env("tracking", motions=clips, num_envs=2, random_start=True)
    td = env.reset(TensorDict({"clip_id": torch.tensor([[1], [0]])}, batch_size=[2]))
    assert env.tracking.clip_id.tolist() == [1, 0] and env.tracking.frame.tolist() == [0, 0]
    td.set("action", torch.zeros(2, 29)).set("_step", torch.tensor([[True], [False]]))
    out = env.step(td)["next"]
    assert env.tracking.frame.tolist() == [1, 0]
    torch.testing.assert_close(out["observation", "student"][1], td["observation", "student"][1])
    assert out["reward"][1] == 0 and out["reward"][0] != 0
    with pytest.raises(ValueError, match="clip_id must index the library's 2 clips"):
        env.reset(TensorDict({"clip_id": torch.tensor([[5], [0]])}, batch_size=[2]))


def test_the_pelvis_assist_pulls_a_seated_clip_toward_its_reference_and_is_off_by_default():
    """The assist's wrench in closed form (spring-dampers toward the next reference frame, on the clip with a seat
    only); scale 0 applies nothing and clears what a previous step held; it lifts a seated robot that would not rise
    by itself; out-of-range scales are refused."""
    from tensordict import TensorDict

    from physiflow.envs.tracking import PelvisAssist

    stand_up = synthesize("stand_up", seed=0).clip
    walk = synthesize("locomotion", seed=0).clip
    quiet = DomainRandomization(push_velocity=0.0, observation_noise=0.0)
    env = make_env("tracking", motions=[stand_up, walk], num_envs=2, random_start=False, randomization=quiet)
    assert env.assist_scale == 0.0
    td = env.reset(TensorDict({"clip_id": torch.tensor([[0], [1]])}, batch_size=[2]))
    pelvis = env.physics.index.pelvis
    env.step(td.set("action", torch.zeros(2, 29)))
    assert not env.physics.datas[0].xfrc_applied[pelvis].any()  # off by default
    env.assist_scale = 0.5
    state = env._state()
    a, t = PelvisAssist(), env.tracking
    nxt = int(t.table.offset[0] + t.frame[0] + 1)
    ref_q, ref_v = t.table.qpos[nxt], t.table.qvel[nxt]
    force = a.stiffness * (ref_q[:3] - state["qpos"][0, :3]) + a.damping * (ref_v[:3] - state["qvel"][0, :3])
    force = force * min(1.0, a.max_force / float(force.norm()))
    wrench = t.assist_wrench(state, 0.5)
    torch.testing.assert_close(wrench[0, :3], 0.5 * force)
    assert (wrench[1] == 0).all()  # the walk has no seat
    env.step(td.set("action", torch.zeros(2, 29)))
    np.testing.assert_allclose(env.physics.datas[0].xfrc_applied[pelvis], wrench[0].numpy())
    env.assist_scale = 0.0
    env.step(td.set("action", torch.zeros(2, 29)))
    assert not env.physics.datas[0].xfrc_applied[pelvis].any()  # cleared once the scale is back at 0
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match="assist_scale must lie in"):
            env.assist_scale = bad
    with pytest.raises(ValueError, match=r"PelvisAssist\.stiffness"):
        PelvisAssist(stiffness=-1.0)
    errors = {}
    for scale in (0.0, 1.0):  # zero residuals on the stand-up, with and without the assist
        env = make_env("tracking", motions=[stand_up], num_envs=1, random_start=False, randomization=quiet)
        env.assist_scale = scale
        td, error = env.reset(), []
        for _ in range(stand_up.num_frames - 1):
            td = env.step(td.set("action", torch.zeros(1, 29)))["next"]
            error.append(float(td["metrics", "body_pos_error_world_m"]))
        errors[scale] = (float(np.mean(error)), float(np.max(error)))
    assert errors[1.0][0] < 0.8 * errors[0.0][0] and errors[1.0][1] < errors[0.0][1], errors
