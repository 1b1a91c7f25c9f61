"""The MuJoCo Warp backend of the tracking env: the same task code, step for step the C backend's.

The tests that run Warp need the optional extra (``pip install 'physiflow[warp]'``: mujoco-warp with its exact
mujoco); they compile MuJoCo Warp's kernels on first use (minutes on CPU, cached afterwards), so they are slow.
"""

import dataclasses
import importlib.util

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs, step_mdp

from physiflow.envs import NO_RANDOMIZATION, DomainRandomization, make_env
from physiflow.motion import MotionLibrary, synthesize

HAS_WARP = importlib.util.find_spec("mujoco_warp") is not None
needs_warp = pytest.mark.skipif(not HAS_WARP, reason="the warp extra is not installed (pip install 'physiflow[warp]')")


def _pair(randomization, tasks=("stand_up", "navigate_sit", "locomotion"), **kw):
    clips = [synthesize(task, seed=0).clip for task in tasks]
    make = lambda backend: make_env("tracking", num_envs=3, backend=backend, randomization=randomization,  # noqa: E731
                                    motions=MotionLibrary(clips, with_bodies=False), seed=3, **kw)
    return make("mujoco"), make("warp")


def test_an_unknown_backend_is_refused_by_name():
    with pytest.raises(ValueError, match="backend must be 'mujoco' or 'warp', got 'bullet'"):
        make_env("tracking", num_envs=1, backend="bullet")


@pytest.mark.skipif(HAS_WARP, reason="checks the message shown without the warp extra")
def test_the_warp_backend_without_the_extra_says_how_to_install_it():
    with pytest.raises(ImportError, match=r"pip install 'physiflow\[warp\]'"):
        make_env("tracking", num_envs=1, backend="warp")


@needs_warp
@pytest.mark.slow
@pytest.mark.parametrize(("randomization", "tasks", "random_start"), [
    # per-world model fields, pushes and the chair of the seated clips, from their first frame
    (dataclasses.replace(DomainRandomization(), push_interval_s=(0.1, 0.2)),
     ("stand_up", "navigate_sit", "locomotion"), False),
    # a moving start at a random phase: C MuJoCo's first substep after its actuation-free reset forward has no
    # servo damping, and Warp reproduces it. (A start with a foot exactly at the floor, distance 0, can be a
    # contact in float32 and not in float64: then the first step differs by a few hundredths, which is why
    # this case is one clip at a phase without such a foot.)
    (NO_RANDOMIZATION, ("locomotion", "locomotion", "locomotion"), True),
])
def test_warp_steps_as_c_mujoco_with_randomisation_pushes_the_chair_and_partial_steps(randomization, tasks,
                                                                                       random_start):
    """The student observation stays within float32 noise of the C backend's, through TorchRL's partial steps."""
    c_env, w_env = _pair(randomization, tasks, random_start=random_start)
    c_td, w_td = c_env.reset(), w_env.reset()
    for k in range(15):
        stepping = torch.tensor([[True], [k % 2 == 0], [True]])
        action = torch.zeros(3, 29)
        c_td = c_env.step(c_td.set("action", action).set("_step", stepping))
        w_td = w_env.step(w_td.set("action", action).set("_step", stepping))
        diff = (c_td["next", "observation", "student"] - w_td["next", "observation", "student"]).abs().max()
        assert diff < 1e-3, (k, float(diff))
        assert torch.equal(c_td["next", "done"], w_td["next", "done"])
        c_td, w_td = step_mdp(c_td), step_mdp(w_td)
    held = w_env.physics.state["qpos"][1].clone()
    w_env.step(w_td.set("action", action).set("_step", torch.tensor([[True], [False], [True]])))
    assert torch.equal(w_env.physics.state["qpos"][1], held)  # a world that does not step stays put
    reset = TensorDict({"_reset": torch.tensor([[False], [True], [False]])}, batch_size=[3])
    c_out, w_out = c_env.reset(reset.clone()), w_env.reset(reset.clone())
    torch.testing.assert_close(w_out["observation", "teacher"], c_out["observation", "teacher"], atol=1e-4, rtol=0)
    check_env_specs(w_env)


@needs_warp
@pytest.mark.slow
def test_the_warp_backend_trains_a_tracker_iteration(tmp_path):
    from physiflow.trainers.tracker import TrackerTrainConfig, TrackerTrainer

    library = MotionLibrary([synthesize("locomotion", seed=0).clip], with_bodies=False)
    with pytest.raises(ValueError, match="use contacts='full'"):
        TrackerTrainConfig(backend="warp")
    config = TrackerTrainConfig(backend="warp", contacts="full", collector="sync", num_envs=4, steps_per_env=4,
                                total_frames=16, epochs=1, minibatches=1, randomization=NO_RANDOMIZATION,
                                eval_every=10**9, world_every_minutes=0.0)
    with pytest.raises(ValueError, match="collector='sync'"):
        TrackerTrainer(library, dataclasses.replace(config, collector="async"), tmp_path)
    trainer = TrackerTrainer(library, config, tmp_path)
    row = trainer.train()
    assert trainer.frames >= 16 and all(torch.isfinite(torch.tensor(v)) for v in row.values())
