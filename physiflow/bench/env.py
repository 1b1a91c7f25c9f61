"""``env`` benchmark: environment step rates against a bare MuJoCo loop, batching, and rendering."""

from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from physiflow.bench import BenchResult, register
from physiflow.envs import NO_RANDOMIZATION, make_dm_env, make_env
from physiflow.envs.scene import render_views


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--steps", type=int, default=1000, help="control steps per timing")
    parser.add_argument("--batch", type=int, default=16, help="envs in the batched timing")
    parser.add_argument("--renders", type=int, default=30, help="ego+exo render pairs timed")


def _zero_policy(td):
    return td.set("action", torch.zeros(td.batch_size + (29,)))


def _torchrl_rate(env, steps: int) -> float:
    env.rollout(10, policy=_zero_policy, break_when_any_done=False)
    start = time.perf_counter()
    env.rollout(steps, policy=_zero_policy, break_when_any_done=False)
    return steps * env.batch_size.numel() / (time.perf_counter() - start)


class _ReplayEnv(EnvBase):
    """An env with ``env``'s specs whose step returns a recorded output: what TorchRL's own per-step
    machinery (step, done handling, ``step_mdp``, rollout stacking) costs with these keys."""

    def __init__(self, env: EnvBase):
        super().__init__(batch_size=env.batch_size, device=env.device)
        self.observation_spec, self.action_spec = env.observation_spec.clone(), env.action_spec.clone()
        self.reward_spec, self.done_spec = env.reward_spec.clone(), env.done_spec.clone()
        self._first = env.reset()
        self._next = env.step(self._first.set("action", env.action_spec.zero()))["next"]

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        return self._first.exclude("action").clone(False)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._next.clone(False)  # shallow: a real step builds new tensors, it copies none

    def _set_seed(self, seed: int | None) -> None:
        """Nothing to seed: every step replays the same recorded output."""


def _dm_rate(env, steps: int) -> float:
    env.reset()
    action = np.zeros(29)
    start = time.perf_counter()
    for _ in range(steps):
        if env.step(action).last():
            env.reset()
    return steps / (time.perf_counter() - start)


def _raw_rate(env, steps: int) -> float:
    """A bare ``mj_step`` loop on the same model (same substeps, PD servos inside), standing."""
    model = env.physics.model.ptr
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("stand").id)
    substeps = env._n_sub_steps
    start = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(model, data, nstep=substeps)
    return steps / (time.perf_counter() - start)


@register("env", _add_arguments)
def run(args: argparse.Namespace) -> BenchResult:
    """Tracking env steps/s (single and batched) vs a bare mj_step loop; ego+exo render time."""
    torch.set_num_threads(1)
    from physiflow.motion import synthesize

    clips = [synthesize("raise_arm", seed=0).clip, synthesize("turn_left", seed=0).clip]
    cfg = {"motions": clips, "randomization": NO_RANDOMIZATION}
    dm_env = make_dm_env("tracking", seed=0, **cfg)
    raw = _raw_rate(dm_env, args.steps)
    dm = _dm_rate(dm_env, args.steps)
    env = make_env("tracking", num_envs=1, **cfg)
    single = _torchrl_rate(env, args.steps)
    floor = _torchrl_rate(_ReplayEnv(env), args.steps)
    batched = _torchrl_rate(make_env("tracking", num_envs=args.batch, **cfg), max(50, args.steps // args.batch))
    scene = make_dm_env("scene", seed=0, from_pixels=True, scene_task="navigate_sit", mode="kinematic")
    scene.reset()
    render_views(scene.task, scene.physics)
    start = time.perf_counter()
    for _ in range(args.renders):
        render_views(scene.task, scene.physics)
    render_ms = 1e3 * (time.perf_counter() - start) / args.renders
    figures = {"env_steps_per_s": single, "raw_mujoco_env_steps_per_s": raw, "ratio": single / raw,
               "dm_env_steps_per_s": dm, "dm_ratio": dm / raw, "torchrl_floor_steps_per_s": floor,
               "ratio_ceiling": (1 / raw) / (1 / raw + 1 / floor), "batched_env_steps_per_s": batched,
               "batched_num_envs": args.batch, "render_ms_pair": render_ms}
    rows = [
        {"what": "bare mj_step loop (20 substeps, PD inside)", "envs": 1, "steps_per_s": raw},
        {"what": "dm_control tracking env (obs, reward, DR off)", "envs": 1, "steps_per_s": dm},
        {"what": "TorchRL tracking env, rollout", "envs": 1, "steps_per_s": single},
        {"what": "TorchRL machinery alone (same keys, recorded step)", "envs": 1, "steps_per_s": floor},
        {"what": "TorchRL tracking env, rollout", "envs": args.batch, "steps_per_s": batched},
        {"what": "ego + exo render, 224x224 (ms per pair)", "envs": 1, "steps_per_s": render_ms},
    ]
    notes = ["1 torch thread; the batched env steps its physics on os.cpu_count() threads (MuJoCo releases the GIL); "
             "physics at 1 kHz, policy at 50 Hz; ratio = TorchRL single env / bare loop",
             "ratio_ceiling = the ratio an env with free observations, rewards and wrappers would reach: bare loop "
             "+ TorchRL's own per-step cost"]
    return BenchResult(figures=figures, rows=rows, notes=notes)
