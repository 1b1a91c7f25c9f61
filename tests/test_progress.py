"""The task's progress as the planner's features: the heading turned and the angle swept around a circled goal,
in closed form from a trajectory (the oracle) and integrated plan by plan from the odometry (the readout)."""

import math

import numpy as np
import pytest
import torch

from physiflow.data.motion_chunks import motion_chunk_dataset
from physiflow.modules.readout import PROGRESS_MEMORY_DIM, TaskReadout, TaskReadoutConfig, hold_side, sweep_around
from physiflow.motion import TASKS, synthesize
from physiflow.motion.tasks import (
    NUM_TASKS,
    ORACLE_DIM,
    ORACLE_PROGRESS,
    ORACLE_SIDE,
    PROGRESS_ORACLE_DIM,
    progress_oracle,
    task_id,
    task_oracle,
)


def _circle(turns: float, *, radius: float = 0.8, centre=(2.0, 1.0), frames: int = 200):
    """Root positions ``[T, 2]`` and headings ``[T]`` of a robot walking ``turns`` counter-clockwise loops around
    ``centre``, facing along its path."""
    angle = np.linspace(0.0, 2 * math.pi * turns, frames)
    root = np.asarray(centre) + radius * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    return root, angle + math.pi / 2


def test_the_oracle_counts_whole_turns_and_loops_that_a_wrapped_angle_forgets():
    root, heading = _circle(1.25)
    progress = progress_oracle("navigate_circle", np.array([2.0, 1.0]), root, heading)
    np.testing.assert_allclose(progress[-1], [2.5, 1.25], atol=1e-9)  # half turns; turns
    assert progress[0].tolist() == [0.0, 0.0]
    # a task that does not circle its goal has no sweep, whatever its path
    walk = progress_oracle("navigation_long", np.array([2.0, 1.0]), root, heading)
    np.testing.assert_allclose(walk[:, 0], progress[:, 0])
    np.testing.assert_array_equal(walk[:, 1], 0.0)
    turn = np.linspace(0.0, -math.pi, 50)  # turning around clockwise, in place
    assert progress_oracle("turn_around", None, np.zeros((50, 2)), turn)[-1, 0] == pytest.approx(-1.0)


def test_task_oracle_with_progress_appends_it_and_the_chunks_carry_it():
    motion = synthesize("navigate_circle", seed=3)
    clip, meta = motion.clip, motion.metadata
    plain = task_oracle("navigate_circle", meta, clip.root_pos, clip.heading)
    full = task_oracle("navigate_circle", meta, clip.root_pos, clip.heading, progress=True)
    assert plain.shape[1] == ORACLE_DIM and full.shape[1] == PROGRESS_ORACLE_DIM
    np.testing.assert_array_equal(full[:, :ORACLE_DIM], plain)
    assert abs(full[-1, ORACLE_PROGRESS][1]) == pytest.approx(1.0, abs=0.05)  # the motion walks one loop
    data = motion_chunk_dataset([motion], stride=2, oracle=True, progress=True)
    assert data["z_vl"].shape[-1] == PROGRESS_ORACLE_DIM
    with pytest.raises(ValueError, match="oracle=True"):
        motion_chunk_dataset([motion], progress=True)


def _odometry(root, heading):
    """The odometry of a trajectory that starts at its first frame (xy in its heading frame, heading turned)."""
    c, s = math.cos(heading[0]), math.sin(heading[0])
    rel = root - root[0]
    xy = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]], axis=1)
    turned = np.concatenate([[0.0], np.cumsum(np.remainder(np.diff(heading) + math.pi, 2 * math.pi) - math.pi)])
    return torch.as_tensor(np.concatenate([xy, turned[:, None], np.zeros((len(root), 1))], axis=1))


def test_the_readout_integrates_the_sweep_plan_by_plan_as_the_oracle_measures_it():
    root, heading = _circle(1.1, frames=120)
    root = np.concatenate([np.zeros((1, 2)) + [4.0, 1.0], root])  # starts 1.2 m off the loop, then circles
    heading = np.concatenate([[math.pi], heading])
    odometry, centre = _odometry(root, heading), np.array([2.0, 1.0])
    memory = torch.zeros(1, PROGRESS_MEMORY_DIM, dtype=torch.float64)
    for t in range(len(root)):  # the goal as the readout sees it: in the current heading frame
        c, s = math.cos(heading[t]), math.sin(heading[t])
        rel = centre - root[t]
        goal = torch.tensor([[c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1]]], dtype=torch.float64)
        swept, memory = sweep_around(goal, odometry[t : t + 1], memory)
    expected = progress_oracle("navigate_circle", centre, root, heading)[-1, 1] * 2 * math.pi
    assert swept.item() == pytest.approx(expected, abs=1e-6) and expected > 2 * math.pi


def test_a_readout_with_progress_writes_it_and_needs_its_memory():
    readout = TaskReadout(TaskReadoutConfig(intent_dim=4, hidden_dim=8, progress=True)).eval()
    assert readout.out_dim == PROGRESS_ORACLE_DIM and readout.memory_width() == PROGRESS_MEMORY_DIM
    assert readout.memory_width(remember=True) == PROGRESS_MEMORY_DIM + 3
    with torch.no_grad():
        readout.heads.weight.zero_()
        readout.heads.bias.zero_()
        readout.heads.bias[task_id("turn_around")] = 5.0
    z, odometry = torch.zeros(2, 4), torch.tensor([[0.0, 0.0, math.pi / 2, 1.0], [0.0, 0.0, -3.0, 1.0]])
    with pytest.raises(ValueError, match="sweep"):
        readout.features(z, odometry)
    features, memory = readout.features(z, odometry, sweep=torch.zeros(2, PROGRESS_MEMORY_DIM))
    torch.testing.assert_close(features[:, ORACLE_PROGRESS], torch.tensor([[0.5, 0.0], [-3.0 / math.pi, 0.0]]))
    assert memory.shape == (2, PROGRESS_MEMORY_DIM) and torch.all(memory[:, 2] == 1)
    assert TaskReadout(TaskReadoutConfig(intent_dim=4, hidden_dim=8)).memory_width() == 0


def test_the_side_of_the_first_plan_is_held_for_the_episode_where_the_estimate_flips():
    """A readout whose side estimate for a circling task flips sign from plan to plan (the instructions name no
    direction) hands the planner the first plan's side at every plan; the memory carries it; a new episode (zero
    memory) takes its own first estimate."""
    readout = TaskReadout(TaskReadoutConfig(intent_dim=4, hidden_dim=8, progress=True)).eval()
    with torch.no_grad():
        readout.heads.weight.zero_()
        readout.heads.bias.zero_()
        readout.heads.bias[task_id("navigate_circle")] = 5.0
    side_bias = NUM_TASKS + 2  # the side head, after the task logits and the goal
    odometry, memory, sides = torch.zeros(1, 4), torch.zeros(1, PROGRESS_MEMORY_DIM), []
    for estimate in (0.3, -0.2, 0.1, -0.4):
        with torch.no_grad():
            readout.heads.bias[side_bias] = estimate
        features, memory = readout.features(torch.zeros(1, 4), odometry, sweep=memory)
        sides.append(features[0, ORACLE_SIDE].item())
    assert sides == [1.0, 1.0, 1.0, 1.0] and memory[0, -1].item() == 1.0
    assert hold_side(torch.tensor([-0.4]), torch.zeros(1, PROGRESS_MEMORY_DIM)).item() == -1.0


def test_training_motions_can_add_resumed_tasks_whose_progress_starts_part_of_the_way_through():
    """``synthesized_task_motions(resumes=N)`` adds N motions of each resumable task that start part of the way
    through (after the motions per task); a resumed loop's chunks' progress starts where the loop was left, not at
    0; a negative count and a task that cannot be resumed are refused."""
    from physiflow.motion.synth import RESUMABLE
    from physiflow.trainers.readout import synthesized_task_motions

    motions = synthesized_task_motions(1, resumes=2)
    assert [m.metadata["task"] for m in motions[:len(TASKS)]] == list(TASKS)
    resumed = motions[len(TASKS):]
    assert [m.metadata["task"] for m in resumed] == [t for t in RESUMABLE for _ in range(2)]
    assert all("progress_before" in m.metadata for m in resumed)
    assert "progress_before" not in motions[TASKS.index("navigate_circle")].metadata
    loops = [m for m in resumed if m.metadata["task"] == "navigate_circle"]
    data = motion_chunk_dataset(loops, stride=10, oracle=True, progress=True)
    first = data["z_vl"][data["episode"] == 0][0, ORACLE_PROGRESS].numpy()
    np.testing.assert_allclose(first, np.asarray(loops[0].metadata["progress_before"]) / [math.pi, 2 * math.pi],
                               rtol=1e-5)
    with pytest.raises(ValueError, match="resumes"):
        synthesized_task_motions(1, resumes=-1)
    with pytest.raises(ValueError, match="cannot be resumed"):
        synthesized_task_motions(1, resumes=1, resume_tasks=("turn_left",))
