"""The system's planned motion as tracker training clips (physiflow.data.planned_motions)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from physiflow.data.planned_motions import (
    is_planned,
    planned_motions,
    planned_motions_about,
    read_planned_motions,
    write_planned_motions,
)
from physiflow.motion import synthesize


@pytest.fixture(scope="module")
def tiny_system(make_tiny_brains):
    from physiflow.modules.system import PhysiFlowSystem

    intent, flow, tracker = make_tiny_brains()
    return PhysiFlowSystem(intent=intent, tracker=tracker, flow=flow)


def test_planned_motions_are_the_kinematic_episodes_executed_trajectories_with_the_scenes_chair(tiny_system):
    from physiflow.eval.tasks import run_episodes

    clips = planned_motions(tiny_system, episodes=1, seed=7, tasks=("stand_up", "raise_arm"))
    assert [c.name for c in clips] == ["planned_stand_up_7", "planned_raise_arm_7"]
    assert all(is_planned(c.name) and c.fps == 50.0 for c in clips)
    assert clips[0].seat is not None and clips[1].seat is None
    record = run_episodes(tiny_system, "physiflow", "kinematic", "raise_arm", episodes=1, seed=7, trajectories=True)[0]
    assert clips[1].num_frames == record["steps"] + 1  # the start and one frame per control step
    np.testing.assert_allclose(clips[1].qpos, record["trajectory"])  # seeded: the same plans again
    assert clips[1].root_pos[0, 2] > 0.6  # the raise-arm scene starts standing
    assert not np.allclose(clips[1].joint_pos[-1], clips[1].joint_pos[0])  # the planner moved it


def test_planned_motions_refuse_what_plans_no_motion(tiny_system):
    with pytest.raises(ValueError, match="episodes"):
        planned_motions(tiny_system, episodes=0)
    with pytest.raises(ValueError, match="ground_truth_motion"):
        planned_motions(tiny_system, episodes=1, variant="ground_truth_motion")
    with pytest.raises(ValueError, match="fly"):
        planned_motions(tiny_system, episodes=1, tasks=("fly",))


def test_planned_motions_round_trip_through_one_file_with_their_seats(tmp_path):
    sit = synthesize("navigate_sit", seed=1).clip
    walk = synthesize("locomotion", seed=2).clip
    clips = [sit, walk.mirrored()]
    path = write_planned_motions(clips, tmp_path / "plans.safetensors", about={"episodes": 1})
    assert not list(tmp_path.glob("*.partial"))
    back = read_planned_motions(path)
    assert [c.name for c in back] == [c.name for c in clips]
    assert dataclasses.asdict(back[0].seat) == pytest.approx(dataclasses.asdict(sit.seat)) and back[1].seat is None
    for a, b in zip(back, clips, strict=True):
        np.testing.assert_allclose(a.qpos, b.qpos, atol=1e-5)
        assert a.fps == b.fps
    assert planned_motions_about(path) == {"episodes": 1}


def test_planned_motions_files_refuse_repeated_names_and_missing_files(tmp_path):
    clip = synthesize("turn_left", seed=0).clip
    with pytest.raises(ValueError, match="unique"):
        write_planned_motions([clip, clip], tmp_path / "plans.safetensors")
    with pytest.raises(ValueError, match="at least one"):
        write_planned_motions([], tmp_path / "plans.safetensors")
    with pytest.raises(FileNotFoundError, match="no planned motions"):
        read_planned_motions(tmp_path / "missing.safetensors")
