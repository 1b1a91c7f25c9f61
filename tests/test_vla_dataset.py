"""VLA dataset generation: records, language-only episodes, atomic episodes, resume, metadata."""

import json

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from physiflow.data.vla_dataset import VLADataset, VLADatasetConfig, generate_vla_dataset
from physiflow.modules.chunking import heading_to_world
from physiflow.motion.tasks import NUM_TASKS, ORACLE_GOAL


@pytest.fixture(scope="module")
def config():
    return VLADatasetConfig(episodes=3, image_size=32, language_only_fraction=0.5, seed=1,
                            tasks=("turn_left", "raise_arm", "turn_around"), extra_time=0.0)


def test_generates_records_at_10hz_with_future_motion(tmp_path, config):
    dataset = generate_vla_dataset(tmp_path, config, progress=False)
    data = dataset.data
    assert len(dataset) == sum(e["samples"] for e in dataset.episodes) > 0
    assert data["pixels", "ego"].dtype == torch.uint8 and data["pixels", "ego"].shape[1:] == (32, 32, 3)
    assert data["motion"].shape[1:] == (10, 38) and data["motion_mask"].shape[1:] == (10,)
    assert torch.all(torch.diff(data["frame"][data["episode"] == 0]) == 5)  # every 5 control steps: 10 Hz
    assert len(dataset.instructions) == len(dataset) and all(dataset.instructions)
    flags = {e["has_images"] for e in dataset.episodes}
    for e in dataset.episodes:
        pixels = data["pixels", "ego"][data["episode"] == e["episode"]]
        assert bool(pixels.any()) == e["has_images"]  # language-only episodes carry no images
    assert all(e["success"] for e in dataset.episodes)  # kinematic replay achieves every task
    meta = dataset.meta
    assert meta["episodes"] == 3 and meta["versions"]["torch"] and sum(meta["task_mix"].values()) == 3
    assert flags <= {True, False}
    for e in dataset.episodes:  # the goal: for a turn, a point 1 m along the final heading, ahead once turned
        rows = data["episode"] == e["episode"]
        assert bool(data["goal_valid"][rows].all()) == (e["task"] != "raise_arm")
        if e["task"] != "raise_arm":
            angle = e["metadata"]["turn_angle"]
            np.testing.assert_allclose(data["goal"][rows][0], [np.cos(angle), np.sin(angle)], atol=1e-5)
            np.testing.assert_allclose(data["goal"][rows][-1], [1.0, 0.0], atol=0.05)
    # the oracle features: the stored goal at each sample; at the start, the first sample's for the whole episode
    oracle, at_start = dataset.oracle(), dataset.oracle(at_start=True)
    np.testing.assert_allclose(oracle[:, ORACLE_GOAL].numpy(), data["goal"].numpy(), atol=1e-5)
    assert torch.equal(oracle[:, :NUM_TASKS].argmax(-1), data["task_id"])
    for e in dataset.episodes:
        rows = dataset.episode_rows(e["episode"])
        torch.testing.assert_close(at_start[rows], oracle[rows[:1]].expand(len(rows), -1))


def test_interrupted_runs_leave_complete_episodes_and_resume(tmp_path, config):
    generate_vla_dataset(tmp_path, VLADatasetConfig(**{**config.__dict__, "episodes": 1}), progress=False)
    (tmp_path / "episodes" / ".000001.partial").mkdir()  # a crash mid-episode leaves only a hidden partial folder
    dataset = VLADataset(tmp_path)
    assert [e["episode"] for e in dataset.episodes] == [0]
    before = dataset.data["state"].clone()
    resumed = generate_vla_dataset(tmp_path, config, progress=False)
    assert [e["episode"] for e in resumed.episodes] == [0, 1, 2]
    np.testing.assert_array_equal(resumed.data["state"][: len(before)].numpy(), before.numpy())
    assert json.loads((tmp_path / "meta.json").read_text())["last_run"]["new_samples"] > 0
    with pytest.raises(FileNotFoundError, match="no VLA dataset"):
        VLADataset(tmp_path / "missing")


def test_a_first_run_cut_off_after_one_episode_leaves_a_readable_dataset(tmp_path, config, monkeypatch):
    import physiflow.data.vla_dataset as vla

    real = vla._episode_results

    def cut_off(*args, **kwargs):
        yield next(iter(real(*args, **kwargs)))
        raise KeyboardInterrupt  # the machine goes down before the second episode

    monkeypatch.setattr(vla, "_episode_results", cut_off)
    with pytest.raises(KeyboardInterrupt):
        generate_vla_dataset(tmp_path, config, progress=False)
    dataset = VLADataset(tmp_path)  # no run ever finished, and the summary is there
    assert [e["episode"] for e in dataset.episodes] == [0] and dataset.meta["episodes"] == 1
    assert dataset.scene_views["image_size"] == config.image_size and len(dataset.data) > 0


def test_readers_share_one_memory_mapped_join_rebuilt_when_the_index_changes(tmp_path, config):
    from tensordict import MemoryMappedTensor

    generate_vla_dataset(tmp_path, VLADatasetConfig(**{**config.__dict__, "episodes": 2}), progress=False)
    first, second = VLADataset(tmp_path), VLADataset(tmp_path)
    assert isinstance(second.data["pixels", "ego"], MemoryMappedTensor)  # pages shared, not a copy per reader
    assert (tmp_path / "consolidated").is_dir() and not list(tmp_path.glob(".consolidated*"))
    for e in first.episodes:  # the join holds each episode's own samples, in the index's order
        episode = TensorDict.load_memmap(tmp_path / "episodes" / f"{e['episode']:06d}")
        rows = second.episode_rows(e["episode"])
        torch.testing.assert_close(second.data["state"][rows], episode["state"])
        torch.testing.assert_close(second.data["pixels", "exo"][rows], episode["pixels", "exo"])
    grown = generate_vla_dataset(tmp_path, config, progress=False)
    assert len(grown) == sum(e["samples"] for e in grown.episodes) > len(first)  # a stale join is rebuilt
    torch.testing.assert_close(grown.data["state"][: len(first)], first.data["state"])


def test_parallel_generation_matches_the_serial_dataset(tmp_path, config):
    serial = generate_vla_dataset(tmp_path / "serial", config, progress=False)
    parallel = generate_vla_dataset(tmp_path / "parallel", config, progress=False, workers=2)
    assert parallel.meta["last_run"]["workers"] == 2
    assert [e["episode"] for e in parallel.episodes] == [e["episode"] for e in serial.episodes]
    torch.testing.assert_close(parallel.data["state"], serial.data["state"])  # same seeds, same episodes
    assert parallel.instructions == serial.instructions


def test_seeds_that_overflow_the_scene_seed_are_refused():
    with pytest.raises(ValueError, match="seed 5000: the scene seeds"):
        VLADatasetConfig(seed=5000)
    with pytest.raises(ValueError, match="episodes must be >= 0"):
        VLADatasetConfig(episodes=-1)


def test_an_episodes_motion_is_rebuilt_from_its_samples(tmp_path, config):
    dataset = generate_vla_dataset(tmp_path, VLADatasetConfig(**{**config.__dict__, "episodes": 2}), progress=False)
    for episode in dataset.episodes:
        rows = dataset.episode_rows(episode["episode"])
        assert torch.all(torch.diff(dataset.data["frame"][rows]) > 0)
        clip = dataset.episode_motion(episode["episode"])
        frames = dataset.data["frame"][rows].numpy()
        np.testing.assert_allclose(clip.state[frames], dataset.data["state"][rows].numpy(), atol=1e-5)
        windows, valid = clip.future_windows(10, frame="heading")
        np.testing.assert_allclose(windows[frames][valid[frames]], dataset.data["motion"][rows].numpy()[
            valid[frames]], atol=1e-4)
    previous = dataset.previous_frames(2)  # the two frames before each sample's state, in its heading frame
    for episode in dataset.episodes:
        rows = dataset.episode_rows(episode["episode"])
        frames = dataset.data["frame"][rows].numpy()
        before = heading_to_world(previous[rows], dataset.data["state"][rows]).numpy()
        back = np.maximum(frames[:, None] - np.array([1, 2]), 0)  # the first frame stands in before the start
        np.testing.assert_allclose(before, dataset.episode_motion(episode["episode"]).state[back], atol=1e-4)
    with pytest.raises(ValueError, match="episode 7 is not in the dataset"):
        dataset.episode_motion(7)
    motion, mask = dataset.motion_tokens(1)  # a consecutive generator's targets: the recorded windows
    assert torch.equal(motion, dataset.data["motion"]) and torch.equal(mask, dataset.data["motion_mask"])
    recomputed, valid = dataset.future_frames(10)
    assert torch.equal(valid, mask)
    torch.testing.assert_close(recomputed[valid], motion[valid], atol=1e-4, rtol=0)
    tokens, valid = dataset.motion_tokens(5)  # a strided generator's: frames 5, 10, ..., 50 after each state
    assert tokens.shape == motion.shape and valid.any() and not valid.all()  # the last second runs past the end
    for episode in dataset.episodes:
        rows = dataset.episode_rows(episode["episode"])
        clip = dataset.episode_motion(episode["episode"])
        windows, inside = clip.future_windows(50, frame="heading")
        frames = dataset.data["frame"][rows].numpy()
        np.testing.assert_array_equal(valid[rows].numpy(), inside[frames][:, 4::5])
        np.testing.assert_allclose(tokens[rows].numpy(), windows[frames][:, 4::5], atol=1e-4)


def test_odometry_of_the_samples_matches_the_scene_env(tmp_path, config):
    """The dataset's odometry (from its samples, 10 Hz) is what the scene env reports at the same steps (50 Hz
    trajectory): the turn's angle by the end, no walk, the time since the start."""
    from physiflow.data.vla_dataset import scene_seed
    from physiflow.envs import make_dm_env

    dataset = generate_vla_dataset(tmp_path, VLADatasetConfig(**{**config.__dict__, "episodes": 1}), progress=False)
    odometry, episode = dataset.odometry(), dataset.episodes[0]
    assert odometry.shape == (len(dataset), 4) and episode["task"] == "turn_left"
    frames = dataset.data["frame"].tolist()
    np.testing.assert_allclose(odometry[:, 3].numpy(), np.array(frames) * 0.02, atol=1e-6)
    np.testing.assert_allclose(odometry[-1, 2], episode["metadata"]["turn_angle"], atol=0.02)
    env = make_dm_env("scene", seed=scene_seed(config.seed, 0), scene_task="turn_left", mode="kinematic",
                      extra_time=config.extra_time)
    timestep, reported = env.reset(), {}
    while not timestep.last():
        reported[env.task.step_index] = timestep.observation["observation/odometry"]
        timestep = env.step(timestep.observation["reference/future"][0])
    np.testing.assert_allclose(np.stack([reported[f] for f in frames]), odometry.numpy(), atol=1e-4)


def test_camera_settings_are_validated_and_recorded(tmp_path, config):
    with pytest.raises(ValueError, match="ego_pitch_deg"):
        VLADatasetConfig(ego_pitch_deg=95.0)
    with pytest.raises(ValueError, match="ego_fovy_deg"):
        VLADatasetConfig(ego_fovy_deg=0.0)
    dataset = generate_vla_dataset(tmp_path, VLADatasetConfig(**{**config.__dict__, "episodes": 1,
                                                                  "ego_pitch_deg": 20.0}), progress=False)
    assert dataset.scene_views == {"image_size": 32, "ego_pitch_deg": 20.0, "ego_fovy_deg": config.ego_fovy_deg}


def test_wandering_paths_reach_the_episodes_and_bad_spreads_are_refused(tmp_path, config):
    """``path_wander_deg`` is refused out of range before any rendering, recorded with the dataset, and the
    episode's motion is the synthesizer's with that spread (the scene env passes it on)."""
    from physiflow.motion import synthesize

    for bad in (-5.0, 90.0):
        with pytest.raises(ValueError, match="path_wander_deg"):
            VLADatasetConfig(path_wander_deg=bad)
    wander = VLADatasetConfig(**{**config.__dict__, "episodes": 1, "tasks": ("navigation_short",),
                                 "path_wander_deg": 40.0})
    dataset = generate_vla_dataset(tmp_path, wander, progress=False)
    assert dataset.meta["config"]["path_wander_deg"] == 40.0
    episode = dataset.episodes[0]
    rebuilt = dataset.episode_motion(episode["episode"]).root_pos[:, :2]
    expected = synthesize("navigation_short", seed=episode["metadata"]["seed"], path_wander_deg=40.0).clip
    np.testing.assert_allclose(rebuilt[: len(expected.root_pos)], expected.root_pos[: len(rebuilt), :2], atol=1e-4)


def test_ego_goal_pixels_project_the_named_object_into_each_samples_view(tmp_path):
    """Where the named object lies in each ego image (the pointer term's target): the pinhole projection from
    the sample's pose, inside the image where valid, invalid for language-only samples."""
    from physiflow.envs.scene_layout import ego_image_points, goal_object_point, set_camera
    from physiflow.robot.conventions import unpack_state
    from physiflow.robot.g1 import EGO_CAMERA, load_g1_model

    config = VLADatasetConfig(episodes=2, image_size=32, language_only_fraction=0.0, seed=1,
                              tasks=("navigation_short", "raise_arm"), extra_time=0.0)
    dataset = generate_vla_dataset(tmp_path, config, progress=False)
    uv, valid = dataset.ego_goal_pixels()
    assert uv.shape == (len(dataset), 2) and valid.dtype == torch.bool
    episode = dataset.data["episode"]
    assert not valid[episode == 1].any()  # raise_arm names no object
    assert valid[episode == 0].any() and bool((uv[valid].abs() <= 1).all())
    model = load_g1_model()
    set_camera(model, EGO_CAMERA, pitch_deg=config.ego_pitch_deg, fovy_deg=config.ego_fovy_deg)
    row = int(torch.nonzero(valid)[0])
    s = unpack_state(dataset.data["state"][row].double())
    qpos = torch.cat([s.root_pos, s.root_quat, s.joint_pos]).numpy()
    point = goal_object_point(dataset.episodes[0]["metadata"])
    expected, inside = ego_image_points(model, qpos, point)
    assert inside[0]
    np.testing.assert_allclose(uv[row].numpy(), expected[0], atol=1e-5)
