"""MotionLibrary: batched interpolated lookup, sampling (uniform, weighted, adaptive), split by clip."""

import numpy as np
import pytest
import torch

from physiflow.motion import MotionLibrary, synthesize


@pytest.fixture(scope="module")
def clips():
    return [synthesize("locomotion", seed=0).clip, synthesize("turn_left", seed=1).clip.resample(30),
            synthesize("raise_arm", seed=2).clip]


@pytest.fixture(scope="module")
def library(clips):
    return MotionLibrary(clips, dtype=torch.float64)


def test_lookup_at_frame_times_returns_the_frames(library, clips):
    ids = torch.tensor([0, 1, 2, 1])
    frames = np.array([5, 17, 0, clips[1].num_frames - 1])
    times = torch.tensor([f / clips[i].fps for i, f in zip(ids.tolist(), frames, strict=True)])
    out = library.lookup(ids, times)
    assert out.batch_size == torch.Size([4])
    for row, (i, f) in enumerate(zip(ids.tolist(), frames, strict=True)):
        np.testing.assert_allclose(out["joint_pos"][row].numpy(), clips[i].joint_pos[f], atol=1e-9)
        np.testing.assert_allclose(out["body_pos"][row].numpy(), clips[i].body_pos[f], atol=1e-9)
        np.testing.assert_allclose(out["state"][row].numpy(), clips[i].state[f], atol=1e-9)
        assert abs(float((out["root_quat"][row] * torch.tensor(clips[i].root_quat[f])).sum())) == pytest.approx(1.0)
    assert out["in_range"].all()


def test_lookup_interpolates_between_frames_and_flags_out_of_range(library, clips):
    clip = clips[0]
    mid = torch.tensor([(10 + 0.5) / clip.fps])
    out = library.lookup(torch.tensor([0]), mid)
    expected = 0.5 * (clip.joint_pos[10] + clip.joint_pos[11])
    np.testing.assert_allclose(out["joint_pos"][0].numpy(), expected, atol=1e-9)
    beyond = library.lookup(torch.tensor([0, 0]), torch.tensor([clip.duration + 1.0, -0.5]))
    assert not beyond["in_range"].any()
    np.testing.assert_allclose(beyond["joint_pos"][0].numpy(), clip.joint_pos[-1], atol=1e-9)
    np.testing.assert_allclose(beyond["joint_pos"][1].numpy(), clip.joint_pos[0], atol=1e-9)


def test_lookup_of_future_offsets_has_trailing_dims(library):
    ids = torch.tensor([0, 2])
    times = torch.tensor([[0.0, 0.1, 0.2], [1.0, 1.1, 1.2]])
    out = library.lookup(ids, times)
    assert out.batch_size == torch.Size([2, 3])
    assert out["body_pos"].shape == (2, 3, 30, 3)


def test_sampling_respects_durations_and_weights(library, clips):
    gen = torch.Generator().manual_seed(0)
    ids, times = library.sample(4000, generator=gen)
    durations = torch.tensor([c.duration for c in clips], dtype=torch.float64)
    assert torch.all(times >= 0) and torch.all(times <= durations[ids] + 1e-9)
    library.set_clip_weights([0.0, 1.0, 0.0])
    ids, _ = library.sample(500, generator=gen)
    assert torch.all(ids == 1)
    library.set_clip_weights([1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="clip weights"):
        library.set_clip_weights([0.0, 0.0, 0.0])


def test_adaptive_sampling_concentrates_on_failures(clips):
    library = MotionLibrary(clips, with_bodies=False)
    gen = torch.Generator().manual_seed(1)
    ids = torch.zeros(200, dtype=torch.long)
    times = torch.full((200,), 2.5)
    for _ in range(20):
        library.record_outcomes(ids, times, torch.ones(200, dtype=torch.bool))
    sampled_ids, sampled_times = library.sample(4000, generator=gen)
    in_bin = (sampled_ids == 0) & (sampled_times >= 2.0) & (sampled_times < 3.0)
    assert in_bin.float().mean() > 0.2  # one bin out of ~20 now draws a quarter of the samples
    uniform_ids, uniform_times = library.sample(4000, adaptive=False, generator=gen)
    uniform_in_bin = (uniform_ids == 0) & (uniform_times >= 2.0) & (uniform_times < 3.0)
    assert uniform_in_bin.float().mean() < 0.1


def test_split_holds_out_whole_clips(library):
    train, val = library.split(0.34, seed=0)
    assert len(train) + len(val) == len(library) and len(val) == 1
    assert not set(train.names) & set(val.names)
    with pytest.raises(ValueError):
        library.split(1.5)


def test_lookup_of_selected_keys(library, clips):
    out = library.lookup(torch.tensor([0]), torch.tensor([[0.0, 0.02]]), keys=("state",))
    assert set(out.keys()) == {"state", "in_range"}
    np.testing.assert_allclose(out["state"][0, 1].numpy(), clips[0].state[1], atol=1e-9)
    with pytest.raises(KeyError, match="unknown lookup keys"):
        library.lookup(torch.tensor([0]), torch.tensor([0.0]), keys=("wings",))


def test_groups_share_the_samples_equally_and_failures_weigh_only_within_a_group(clips):
    library = MotionLibrary(clips, with_bodies=False)
    groups = ["walk", "walk", "arm"]
    ids = torch.zeros(200, dtype=torch.long)
    for _ in range(20):  # clip 0 fails everywhere: without groups it takes nearly all the samples
        library.record_outcomes(ids, torch.rand(200) * clips[0].duration, torch.ones(200, dtype=torch.bool))
    assert library.group_shares(groups)["walk"] > 0.8
    library.set_clip_groups(groups)
    shares = library.group_shares(groups)
    assert shares == pytest.approx({"arm": 0.5, "walk": 0.5})
    drawn, _ = library.sample(6000, generator=torch.Generator().manual_seed(2))
    assert (drawn == 2).float().mean().item() == pytest.approx(0.5, abs=0.03)
    assert (drawn == 0).sum() > 5 * (drawn == 1).sum()  # within its group the failing clip still leads
    with pytest.raises(ValueError, match="one name per clip"):
        library.set_clip_groups(["walk"])
    library.set_clip_groups(None)
    assert library.group_shares(groups)["walk"] > 0.8


def test_the_tracker_example_names_each_clip_family(load_example):

    example = load_example("train_tracker")
    clip = synthesize("turn_left", seed=3).clip
    assert [example.motion_family(n) for n in (clip.name, clip.mirrored().name, "B_Fence1")] == \
        ["turn_left", "turn_left", "real"]
    planned = "planned_navigate_sit_5003"
    assert [example.motion_family(n) for n in (planned, planned + "_mirrored", "planned_B_Fence1")] == \
        ["planned_navigate_sit", "planned_navigate_sit", "real"]


def test_the_tracker_example_starts_episodes_off_the_reference_by_the_noise_asked_for(load_example):
    from physiflow.envs.tracking import BEYONDMIMIC_START_NOISE

    example = load_example("train_tracker")
    assert example.start_noise(None) == BEYONDMIMIC_START_NOISE
    wide = example.start_noise(0.2)
    assert wide.position == (0.2, 0.2, BEYONDMIMIC_START_NOISE.position[2])
    assert wide.orientation == BEYONDMIMIC_START_NOISE.orientation and wide.joints == BEYONDMIMIC_START_NOISE.joints
