"""The hierarchical policy: rates, recurrent state, partial resets, collectors, swapped brains, export."""

import functools

import pytest
import torch
from torchrl.collectors import Collector, MultiSyncCollector

from physiflow.data.motion_chunks import task_latents
from physiflow.modules.hierarchy import (
    HierarchicalPolicy,
    HierarchyConfig,
    KinematicController,
    ReferencePlanner,
    TaskIntent,
    TrackerController,
    hierarchical_scene_env,
)
from physiflow.modules.tracker import MotionTracker, TrackerConfig


def _playback(**kw) -> HierarchicalPolicy:
    return HierarchicalPolicy(intent=TaskIntent(task_latents()), planner=ReferencePlanner(),
                              controller=KinematicController(), **kw)


def test_plans_at_10hz_and_keeps_its_state_in_the_tensordict():
    policy = _playback(profile=True)
    env = hierarchical_scene_env(num_envs=2, mode="kinematic", scene_task="turn_left")
    td = env.rollout(23, policy, break_when_any_done=False)
    assert policy.calls["planner"] == 5 and policy.calls["controller"] == 23  # both envs at steps 0, 5, ..., 20
    assert td["hierarchy", "step"][0, :, 0].tolist() == list(range(23))
    assert td["next", "hierarchy", "cursor"][0, :7, 0].tolist() == [1, 2, 3, 4, 5, 1, 2]
    # kinematic playback of the ground-truth chunks: every step lands on the scene's next reference frame
    torch.testing.assert_close(td["next", "observation", "state"], td["next", "reference", "state"], atol=1e-5, rtol=0)


def test_torchrl_finds_the_recurrent_state_primer():
    from torchrl.envs import TensorDictPrimer
    from torchrl.modules.utils import get_primers_from_module

    policy = _playback()
    primer = get_primers_from_module(policy)
    assert isinstance(primer, TensorDictPrimer)
    assert set(primer.primers.keys(True, True)) == set(policy.state_spec().keys(True, True))


def test_partial_resets_restart_only_the_finished_env_and_playback_succeeds():
    policy = _playback()
    env = hierarchical_scene_env(num_envs=2, mode="kinematic", scene_task="raise_arm", extra_time=0.0, seed=3)
    td = env.rollout(400, policy, break_when_any_done=False)
    done = td["next", "done"][..., 0]
    first = [int(done[b].nonzero()[0]) for b in range(2)]
    assert first[0] != first[1], "the two episodes should have different lengths"
    b, t = (0, first[0]) if first[0] < first[1] else (1, first[1])
    assert bool(td["next", "success"][b, t])  # the ground-truth motion played back fulfils the task
    assert td["hierarchy", "step"][b, t + 1, 0] == 0 and td["is_init"][b, t + 1]
    assert td["hierarchy", "step"][1 - b, t + 1, 0] == t + 1  # the other env runs on


def test_runs_in_collectors_single_and_multi_process():
    policy = _playback()
    collector = Collector(hierarchical_scene_env(mode="kinematic"), policy, frames_per_batch=12, total_frames=24)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2 and batches[1]["hierarchy", "step"][..., 0].min() == 12
    make = functools.partial(hierarchical_scene_env, mode="kinematic", scene_task="turn_left")
    multi = MultiSyncCollector([make, make], policy, frames_per_batch=20, total_frames=20)
    (batch,) = list(multi)
    multi.shutdown()
    assert batch.numel() == 20 and torch.isfinite(batch["action"]).all()


def test_tracker_controller_closes_the_loop_in_physics():
    tracker = MotionTracker(TrackerConfig(student_dim=506, teacher_dim=755))  # the tracking task's sizes
    policy = HierarchicalPolicy(intent=TaskIntent(task_latents()), planner=ReferencePlanner(),
                                controller=TrackerController(tracker))
    env = hierarchical_scene_env(mode="physics", scene_task="raise_arm")
    td = env.rollout(8, policy)
    assert td["action"].shape == (1, 8, 29) and torch.isfinite(td["action"]).all()
    assert not td["next", "fallen"].any()
    with pytest.raises(ValueError, match="condition_on"):
        HierarchyConfig(condition_on="nowhere")


@pytest.mark.parametrize("action_scaling", ["uniform", "torque"])
def test_tracker_controller_clips_its_actions_as_the_tracking_env_that_trained_it(action_scaling):
    from tensordict import TensorDict

    from physiflow.modules.hierarchy import CURRENT, HISTORY, PREVIOUS, RAW_ACTION, ROBOT, TARGET

    tracker = MotionTracker(TrackerConfig(student_dim=506, teacher_dim=755, action_scaling=action_scaling,
                                          pd_gains="armature" if action_scaling == "torque" else "stiff"))
    env = tracker.make_env(num_envs=1)
    torch.testing.assert_close(tracker.config.action_bound(), env.action_spec.space.high[0].cpu())
    env.close()
    with torch.no_grad():
        tracker.student_head.net[-1].bias.fill_(50.0)  # a mean far outside the range
    state = hierarchical_scene_env(mode="physics", scene_task="raise_arm").reset()["reference", "state"].float()
    td = TensorDict({("observation", "proprio"): torch.zeros(1, 465), HISTORY: torch.zeros(1, 5, 29),
                     ROBOT: state, PREVIOUS: state, CURRENT: state, TARGET: state}, batch_size=[1])
    td = TrackerController(tracker)(td)
    bound = tracker.config.action_bound()
    torch.testing.assert_close(td[RAW_ACTION][0], bound)  # what the last-action slots will hold
    scale = tracker.config.joint_action_scale()
    torch.testing.assert_close(td["action"][0], state[0, 9:] + scale * bound)


def test_the_brains_are_tensordict_modules_with_declared_keys_and_bad_ones_are_named():
    from tensordict import TensorDict
    from tensordict.nn import TensorDictModuleBase
    from torch import nn

    from physiflow.modules.hierarchy import ACTION, CHUNK, Z_VL, LatentVerbController

    tracker = MotionTracker(TrackerConfig(student_dim=506, teacher_dim=755))
    policy = HierarchicalPolicy(intent=TaskIntent(task_latents()), planner=ReferencePlanner(),
                                controller=TrackerController(tracker))
    for brain, out in ((policy.intent, Z_VL), (policy.planner, CHUNK), (policy.controller, ACTION)):
        assert isinstance(brain, TensorDictModuleBase) and brain.in_keys and out in brain.out_keys
    assert {"task_id", ("reference", "future"), ("observation", "proprio")} <= set(policy.in_keys)
    with pytest.raises(TypeError, match="controller must be a TensorDictModuleBase"):
        HierarchicalPolicy(intent=TaskIntent(task_latents()), planner=None, controller=nn.Linear(2, 2))
    leverb = HierarchicalPolicy(intent=TaskIntent(task_latents()), planner=None,
                                controller=LatentVerbController(nn.Linear(256 + 465, 29)))
    td = TensorDict({("observation", "state"): torch.zeros(2, 38), "task_id": torch.zeros(2, 1, dtype=torch.long)},
                    batch_size=[2])
    with pytest.raises(KeyError, match=r"LatentVerbController needs key \('observation', 'proprio'\)"):
        leverb(td)
