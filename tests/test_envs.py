"""G1 environments: TorchRL specs, dm_env conformance, batching, determinism, randomisation, faults."""

import unittest

import numpy as np
import pytest
import torch
from dm_env import test_utils
from torchrl.envs.utils import check_env_specs

from physiflow.envs import NO_RANDOMIZATION, DomainRandomization, make_dm_env, make_env
from physiflow.envs.randomization import NominalModel
from physiflow.motion import synthesize
from physiflow.motion.kinematics import SEAT_SETBACK


@pytest.fixture(scope="module")
def clips():
    return [synthesize("raise_arm", seed=0).clip, synthesize("turn_left", seed=1).clip]


def test_tracking_env_passes_check_env_specs(clips):
    env = make_env("tracking", motions=clips, num_envs=2, seed=3)
    check_env_specs(env)
    td = env.rollout(5, break_when_any_done=False)
    assert td["next", "observation", "student"].shape == (2, 5, 515)
    assert td["next", "observation", "teacher"].shape == (2, 5, 764)
    assert td["next", "metrics", "joint_error_rad"].shape == (2, 5, 1)
    assert torch.isfinite(td["next", "reward"]).all()


def test_scene_env_with_pixels_passes_check_env_specs():
    env = make_env("scene", from_pixels=True, num_envs=2, seed=0, image_size=64, scene_task="turn_left")
    check_env_specs(env)
    td = env.reset()
    assert td["pixels", "ego"].shape == (2, 64, 64, 3) and td["pixels", "ego"].dtype == torch.uint8
    assert td["pixels", "exo"].shape == (2, 64, 64, 3)
    assert isinstance(td["instruction"][0], str) and td["instruction"][0]
    assert not torch.equal(td["pixels", "ego"][0], td["pixels", "exo"][0])
    env.close()  # frees each renderer on the thread whose GL context it uses


def test_scene_kinematic_mode_takes_states():
    env = make_env("scene", num_envs=1, seed=0, mode="kinematic", scene_task="raise_arm")
    check_env_specs(env)
    assert env.action_spec.shape == (1, 38)


class TrackingConformance(test_utils.EnvironmentTestMixin, unittest.TestCase):
    def make_object_under_test(self):
        clip = synthesize("raise_arm", seed=0).clip.slice(0, 30)  # short: episodes end inside the sequence
        return make_dm_env("tracking", motions=[clip], seed=0)


class SceneConformance(test_utils.EnvironmentTestMixin, unittest.TestCase):
    def make_object_under_test(self):
        return make_dm_env("scene", seed=0, scene_task="turn_left", from_pixels=True, image_size=32, extra_time=0.0)


def _rollout(env, steps=20):
    torch.manual_seed(0)
    return env.rollout(steps, policy=lambda td: td.set("action", 0.3 * torch.ones(td.batch_size + (29,))),
                       break_when_any_done=False)


def test_same_seed_same_rollout_different_seed_differs(clips):
    randomized = DomainRandomization()
    a = _rollout(make_env("tracking", motions=clips, num_envs=2, seed=5, randomization=randomized))
    b = _rollout(make_env("tracking", motions=clips, num_envs=2, seed=5, randomization=randomized))
    c = _rollout(make_env("tracking", motions=clips, num_envs=2, seed=6, randomization=randomized))
    torch.testing.assert_close(a["next", "observation", "teacher"], b["next", "observation", "teacher"])
    assert not torch.allclose(a["next", "observation", "teacher"], c["next", "observation", "teacher"])


def test_episode_failures_reach_the_shared_motion_library(clips):
    """Falls are reported once per episode to the library that all envs of the batch sample from."""
    from physiflow.motion.library import MotionLibrary

    library = MotionLibrary(list(clips), with_bodies=False)
    before = library.bin_failure.clone()
    env = make_env("tracking", num_envs=2, seed=0, motions=library, randomization=NO_RANDOMIZATION)
    td, generator, falls = env.reset(), torch.Generator().manual_seed(1), 0
    for _ in range(80):
        out, td = env.step_and_maybe_reset(td.set("action", 4.0 * torch.randn(2, 29, generator=generator)))
        falls += int(out["next", "terminated"].sum())
    assert falls > 0
    changed = library.bin_failure != before
    assert changed.any() and (library.bin_failure[changed] > before[changed]).all()  # failures raise the rates


def test_partial_reset_only_resets_masked_envs(clips):
    env = make_env("tracking", motions=clips, num_envs=3, seed=0)
    td = env.reset()
    td = env.rand_step(td)
    before = td["next", "observation", "teacher"].clone()
    reset = env.reset(td["next"].clone().set("_reset", torch.tensor([[False], [True], [False]])))
    torch.testing.assert_close(reset["observation", "teacher"][[0, 2]], before[[0, 2]])
    assert not torch.allclose(reset["observation", "teacher"][1], before[1])


def test_bad_actions_are_named(clips):
    env = make_env("tracking", motions=clips, num_envs=2)
    td = env.reset()
    with pytest.raises(ValueError, match=r"key 'action' must have shape \(2, 29\), got \(2, 28\)"):
        env.step(td.set("action", torch.zeros(2, 28)))
    action = torch.zeros(2, 29)
    action[1, 4] = float("nan")
    with pytest.raises(ValueError, match=r"key 'action' holds non-finite values for envs \[1\]"):
        env.step(td.set("action", action))
    dm = make_dm_env("tracking", motions=clips)
    dm.reset()
    with pytest.raises(ValueError, match=r"action must have shape \(29,\)"):
        dm.step(np.zeros(30))


def test_divergence_terminates_only_the_affected_env(clips):
    env = make_env("tracking", motions=clips, num_envs=2, seed=0, randomization=NO_RANDOMIZATION)
    td = env.reset()
    env.physics.datas[1].qvel[6:] = 1e6  # blow up env 1
    out = env.step(td.set("action", torch.zeros(2, 29)))["next"]
    assert out["diverged"].tolist() == [[False], [True]]
    assert out["terminated"].tolist() == [[False], [True]]
    for key in out.keys(include_nested=True, leaves_only=True):
        if out[key].is_floating_point():
            assert torch.isfinite(out[key]).all(), key
    follow = env.step(out.clone().set("action", torch.zeros(2, 29)))["next"]  # env 0 carries on
    assert not follow["done"][0]


def test_physics_rate_is_configurable(clips):
    slow = make_dm_env("tracking", motions=clips, timestep=0.002)
    assert slow.physics.timestep() == pytest.approx(0.002)
    assert slow.control_timestep() == pytest.approx(0.02)  # 10 physics steps per control step
    assert make_dm_env("tracking", motions=clips).physics.timestep() == pytest.approx(0.001)
    with pytest.raises(ValueError, match="must be a multiple of timestep"):
        make_dm_env("tracking", motions=clips, timestep=0.003)
    with pytest.raises(ValueError, match="unknown configuration keys \\['gravity'\\]"):
        make_dm_env("tracking", motions=clips, gravity=3)


def test_domain_randomization_changes_the_model_per_episode(clips):
    env = make_dm_env("tracking", motions=clips, seed=0, randomization=DomainRandomization(friction=(0.5, 0.6)))
    env.reset()
    model = env.physics.model.ptr
    nominal = NominalModel.of(make_dm_env("tracking", motions=clips, randomization=NO_RANDOMIZATION).physics.model.ptr)
    first_friction = model.geom_friction[:, 0].copy()
    assert np.all(first_friction <= 0.6 * nominal.geom_friction[:, 0] + 1e-12)
    masses = model.body_mass.copy()
    env.reset()
    assert not np.allclose(model.body_mass, masses)
    plain = make_dm_env("tracking", motions=clips, randomization=NO_RANDOMIZATION)
    plain.reset()
    np.testing.assert_allclose(plain.physics.model.ptr.body_mass, nominal.body_mass)


def test_reference_state_init_and_zero_residual_tracking(clips):
    env = make_dm_env("tracking", motions=[clips[0]], seed=0, randomization=NO_RANDOMIZATION, random_start=False)
    ts = env.reset()
    assert ts.observation["metrics"][0] < 1e-6  # the robot starts on the reference
    errors = []
    for _ in range(25):
        ts = env.step(np.zeros(29))
        errors.append(ts.observation["metrics"][1])
        assert not ts.last()
    assert np.mean(errors) < 0.05  # PD on the reference keeps a slow arm raise within 5 cm
    from dataclasses import astuple

    from physiflow.envs.tracking import TrackingRewards

    best = sum(term[0] for term in astuple(TrackingRewards()) if isinstance(term, tuple))  # every kernel at 1
    assert 0 < ts.reward < best


def test_scene_kinematic_replay_achieves_every_task():
    from physiflow.motion import TASKS

    for task in TASKS:
        env = make_dm_env("scene", seed=1, scene_task=task, mode="kinematic", extra_time=0.2)
        ts = env.reset()
        assert ts.observation["instruction"] == env.task.motion.instruction
        while not ts.last():
            ts = env.step(ts.observation["reference/future"][0])
        assert ts.observation["success"][0], (task, env.task.evaluate())


def test_scene_success_fails_when_the_robot_does_nothing():
    env = make_dm_env("scene", seed=2, scene_task="navigation_short", mode="kinematic", extra_time=0.0)
    ts = env.reset()
    start = ts.observation["observation/state"].copy()
    while not ts.last():
        ts = env.step(start)
    assert not ts.observation["success"][0]


def test_scene_layout_matches_the_metadata():
    env = make_dm_env("scene", seed=4, scene_task="navigate_sit", mode="kinematic")
    env.reset()
    meta, model = env.task.motion.metadata, env.physics.model.ptr
    seat = model.body("chair0").id
    facing = np.array([np.cos(meta["chair_yaw"]), np.sin(meta["chair_yaw"])])
    # the pelvis sits on the seat's front half: the chair's centre stands SEAT_SETBACK behind that point
    np.testing.assert_allclose(model.body_pos[seat, :2], np.asarray(meta["seat_position"]) - SEAT_SETBACK * facing,
                               atol=1e-9)
    env.physics.forward()
    seat_geom = model.geom("chair0_seat").id
    top = env.physics.data.geom_xpos[seat_geom, 2] + model.geom_size[seat_geom, 2]
    assert top == pytest.approx(meta["seat_height"], abs=1e-6)
    assert meta["color"] in env.task.motion.instruction


def test_the_walls_enclose_the_room_and_nothing_stands_between_the_start_and_the_goal():
    """The four walls stand on the room's sides, each along its side (world geoms keep the orientation they were
    compiled with: a wall turned only in ``geom_quat`` once cut through the middle of every room), and no wall
    crosses the straight line from the start to the named object."""
    env = make_dm_env("scene", seed=7, scene_task="navigation_long", mode="kinematic")
    env.reset()
    layout, model, data = env.task.layout, env.physics.model.ptr, env.physics.data.ptr
    goal = np.asarray(env.task.motion.metadata["item_position"])
    for i in range(4):
        geom = model.geom(f"wall{i}").id
        offset = data.geom_xpos[geom, :2] - layout.room_center
        assert np.linalg.norm(offset) == pytest.approx(layout.room_half)
        along = data.geom_xmat[geom].reshape(3, 3)[:2, 0]  # the box's long axis
        assert abs(along @ offset) < 1e-6 * layout.room_half
        normal = offset / layout.room_half
        for point in np.linspace([0.0, 0.0], goal, 20):  # the walk to the goal stays on the room's side of it
            assert (point - layout.room_center) @ normal < layout.room_half


def test_exo_cameras_stand_behind_the_start_and_see_it():
    from physiflow.envs.scene_layout import EXO_AZIMUTH_DEG

    for seed, task in enumerate(["navigation_long", "turn_left", "navigate_circle", "stand_up"]):
        env = make_dm_env("scene", seed=seed, scene_task=task, mode="kinematic")
        env.reset()
        camera, target = env.task.layout.cameras[0]
        azimuth = np.degrees(np.arctan2(camera[1] - target[1], camera[0] - target[0]))
        # behind the start, which faces +x (the look-at point is jittered by up to 0.3 m around the task area)
        assert abs(abs(azimuth) - 180.0) <= EXO_AZIMUTH_DEG + 20.0
        assert camera[0] < target[0]


def test_tracking_env_passes_check_env_specs_in_torchrl_batches_and_transforms(clips):
    """TorchRL users wrap our env in its own batching and transforms (factories that pickle: functools.partial)."""
    import functools

    from torchrl.envs import ParallelEnv, SerialEnv, StepCounter, TransformedEnv

    factory = functools.partial(make_env, "tracking", motions=clips, seed=0)
    for env in (SerialEnv(2, factory), ParallelEnv(2, factory), TransformedEnv(factory(), StepCounter())):
        check_env_specs(env)
        assert env.rollout(3)["next", "observation", "student"].shape[-1] == 515
        env.close()


def test_partial_steps_leave_the_other_scene_envs_as_they_are():
    """torchrl's "_step" mask: an evaluation stops the envs whose episode is over (no re-synthesis, no physics)."""
    env = make_env("scene", num_envs=2, seed=0, mode="kinematic", scene_task="raise_arm")
    td = env.reset()
    td.set("action", td["reference", "future"][:, 0].clone())
    before = env.envs[1].task.step_index
    out = env.step(td.clone().set("_step", torch.tensor([[True], [False]])))["next"]
    assert env.envs[0].task.step_index == 1 and env.envs[1].task.step_index == before
    torch.testing.assert_close(out["observation", "state"][1], td["observation", "state"][1])
    assert out["reward"][1] == 0


def test_ego_camera_pitch_and_view_in_closed_form():
    """The re-aimed camera reproduces the G1 MJCF's own mount at its pitch, and the projection test agrees with
    the field of view's edges."""
    import math

    from physiflow.envs.scene_layout import camera_pitch_deg, ego_camera_quat, in_camera_view, set_camera
    from physiflow.robot.g1 import EGO_CAMERA, load_g1_model

    model = load_g1_model()
    mount = camera_pitch_deg(model, EGO_CAMERA)
    np.testing.assert_allclose(np.abs(ego_camera_quat(mount) @ model.cam_quat[model.camera(EGO_CAMERA).id]), 1.0,
                               atol=1e-6)
    set_camera(model, EGO_CAMERA, pitch_deg=30.0, fovy_deg=90.0)
    assert camera_pitch_deg(model, EGO_CAMERA) == pytest.approx(30.0)
    assert model.cam_fovy[model.camera(EGO_CAMERA).id] == 90.0
    # a camera at the origin looking along +x (columns: right = -y, up = +z, backward = -x), fovy 60
    mat = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    edge = math.tan(math.radians(30.0))
    points = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [1.0, 0.0, 0.99 * edge], [1.0, 0.0, 1.01 * edge],
                       [1.0, -0.99 * edge, 0.0], [1.0, 1.01 * edge, 0.0]])
    assert in_camera_view(points, np.zeros(3), mat, 60.0).tolist() == [True, False, True, False, True, False]
    for field, value in (("ego_pitch_deg", -90.0), ("ego_fovy_deg", 180.0)):
        with pytest.raises(ValueError, match=field):
            make_dm_env("scene", **{field: value})
    env = make_dm_env("scene", seed=0, scene_task="navigation_long", mode="kinematic", ego_pitch_deg=25.0)
    assert camera_pitch_deg(env.physics.model.ptr, EGO_CAMERA) == pytest.approx(25.0)


def test_goal_object_is_in_the_default_ego_view_of_a_navigation_start():
    """With the scenes' default camera the item of a navigation episode straight ahead is in the first ego
    image (the MJCF's mount, 47.6 degrees down, sees only the floor at the robot's feet)."""
    from physiflow.envs.scene_layout import (
        EGO_FOVY_DEG,
        EGO_PITCH_DEG,
        ego_view_contains,
        goal_object_point,
        set_camera,
    )
    from physiflow.robot.g1 import EGO_CAMERA, load_g1_model

    motion = synthesize("navigation_long", seed=0, item_position=[4.0, 0.0])
    point, qpos = goal_object_point(motion.metadata), motion.clip.qpos[0]
    model = load_g1_model()
    assert not ego_view_contains(model, qpos, point)
    set_camera(model, EGO_CAMERA, pitch_deg=EGO_PITCH_DEG, fovy_deg=EGO_FOVY_DEG)
    assert ego_view_contains(model, qpos, point)
    assert goal_object_point(synthesize("turn_left", seed=0).metadata) is None
