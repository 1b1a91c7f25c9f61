"""``env`` benchmark: environment step rates against bare MuJoCo (single env, and the batched training env),
and rendering.

The training figures: ``train_env_steps_per_s`` is the batched tracking env at the trainer's defaults
(envs, physics rate, domain randomisation) stepped by a torchrl ``Collector`` with a seeded random policy;
``raw_physics_steps_per_s`` steps the same compiled models bare, with the same threads, through the same
trajectory: every step starts from the state the env's step started from (``mj_setState``) and holds the PD
targets it held, so both do the same physics; ``train_env_ratio`` is the first over the second.
"""

from __future__ import annotations

import argparse
import os
import time
from concurrent.futures import ThreadPoolExecutor

import mujoco
import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from physiflow.bench import BenchResult, env_steps_per_s, positive_int, register
from physiflow.envs import NO_RANDOMIZATION, make_dm_env, make_env
from physiflow.envs.scene import render_views


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--steps", type=positive_int, default=1000, help="control steps per timing")
    parser.add_argument("--batch", type=positive_int, default=16, help="envs in the batched timing")
    parser.add_argument("--renders", type=positive_int, default=30, help="ego+exo render pairs timed")
    parser.add_argument("--train-batches", type=positive_int, default=8,
                        help="collector batches timed on the training env (after one warm-up batch)")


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
    substeps = round(env.control_timestep() / env.physics.timestep())
    start = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(model, data, nstep=substeps)
    return steps / (time.perf_counter() - start)


_FULL_STATE = mujoco.mjtState.mjSTATE_FULLPHYSICS | mujoco.mjtState.mjSTATE_WARMSTART


def _random_policy(seed: int, scale: float = 0.1):
    generator = torch.Generator().manual_seed(seed)
    return lambda td: td.set("action", scale * torch.randn(td.batch_size + (29,), generator=generator))


def _training_env(clips):
    from physiflow.trainers.tracker import TrackerTrainConfig

    c = TrackerTrainConfig()
    return make_env("tracking", num_envs=c.num_envs, motions=clips, **c.task_kwargs()), c


def _collector_rate(env, steps_per_env: int, batches: int) -> float:
    """Env steps/s of a torchrl ``Collector`` on ``env`` (one warm-up batch, then ``batches`` timed)."""
    from torchrl.collectors import Collector

    frames = env.batch_size.numel() * steps_per_env
    collector = Collector(env, _random_policy(0), frames_per_batch=frames, total_frames=frames * (batches + 1))
    start = None
    for i, _ in enumerate(collector):
        start = time.perf_counter() if i == 0 else start
    rate = frames * batches / (time.perf_counter() - start)
    collector.shutdown()
    return rate


def _record_trajectory(env, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """The physics of ``steps`` env steps: the state each env starts each step from ``[steps, N, S]`` and
    the PD targets it holds ``[steps, N, 29]`` (resets included, as they happen)."""
    physics, states, targets = env.physics, [], []
    step = physics.step

    def recording_step(held, rows=None):
        states.append(np.stack([_full_state(m, d) for m, d in zip(physics.models, physics.datas, strict=True)]))
        targets.append(np.array(held.cpu() if torch.is_tensor(held) else held))  # a copy either way
        return step(held, rows)

    physics.step = recording_step  # a benchmark-only wrapper around the public step
    try:
        env.rollout(steps, policy=_random_policy(1), break_when_any_done=False)
    finally:
        del physics.step
    return np.stack(states), np.stack(targets)


def _full_state(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    state = np.empty(mujoco.mj_stateSize(model, _FULL_STATE))
    mujoco.mj_getState(model, data, state, _FULL_STATE)
    return state


def _raw_replay_rate(env, states: np.ndarray, targets: np.ndarray) -> float:
    """Bare physics steps/s over a recorded trajectory: same models, substeps and thread layout as the env
    (env ``i`` on thread ``i % threads``), no task code."""
    physics = env.physics
    models, n = physics.models, len(physics.models)
    datas = [mujoco.MjData(m) for m in models]
    actuators, substeps = physics.index.actuators, physics.substeps
    threads = min(n, os.cpu_count() or 1)
    groups = [range(w, n, threads) for w in range(threads)]

    def run(group, t):
        for i in group:
            mujoco.mj_setState(models[i], datas[i], states[t, i], _FULL_STATE)
            datas[i].ctrl[actuators] = targets[t, i]
            mujoco.mj_step(models[i], datas[i], substeps)

    with ThreadPoolExecutor(max(threads - 1, 1)) as pool:
        start = time.perf_counter()
        for t in range(len(states)):
            futures = [pool.submit(run, g, t) for g in groups[1:]]
            run(groups[0], t)
            for future in futures:
                future.result()
        elapsed = time.perf_counter() - start
    return len(states) * n / elapsed


def _training_figures(clips, args) -> dict[str, float | int]:
    env, config = _training_env(clips)
    train = _collector_rate(env, config.steps_per_env, args.train_batches)  # the collector closes the env
    env, _ = _training_env(clips)
    states, targets = _record_trajectory(env, config.steps_per_env * args.train_batches)
    raw = _raw_replay_rate(env, states, targets)
    return {"train_env_steps_per_s": train, "raw_physics_steps_per_s": raw, "train_env_ratio": train / raw,
            "train_num_envs": config.num_envs, "train_timestep": config.timestep,
            "train_physics_threads": min(config.num_envs, os.cpu_count() or 1)}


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
    single = env_steps_per_s(env, args.steps)
    floor = env_steps_per_s(_ReplayEnv(env), args.steps)
    batched = env_steps_per_s(make_env("tracking", num_envs=args.batch, **cfg), max(50, args.steps // args.batch))
    scene = make_dm_env("scene", seed=0, from_pixels=True, scene_task="navigate_sit", mode="kinematic")
    scene.reset()
    render_views(scene.task, scene.physics)
    start = time.perf_counter()
    for _ in range(args.renders):
        render_views(scene.task, scene.physics)
    render_ms = 1e3 * (time.perf_counter() - start) / args.renders
    figures = {**_training_figures(None, args), "env_steps_per_s": single, "raw_mujoco_env_steps_per_s": raw,
               "ratio": single / raw,
               "dm_env_steps_per_s": dm, "dm_ratio": dm / raw, "torchrl_floor_steps_per_s": floor,
               "ratio_ceiling": (1 / raw) / (1 / raw + 1 / floor), "batched_env_steps_per_s": batched,
               "batched_num_envs": args.batch, "render_ms_pair": render_ms}
    rows = [
        {"what": "training env, torchrl Collector, random policy (DR on)", "envs": figures["train_num_envs"],
         "steps_per_s": figures["train_env_steps_per_s"]},
        {"what": "same models bare, same trajectory and threads", "envs": figures["train_num_envs"],
         "steps_per_s": figures["raw_physics_steps_per_s"]},
        {"what": "bare mj_step loop (20 substeps, PD inside)", "envs": 1, "steps_per_s": raw},
        {"what": "dm_control tracking env (obs, reward, DR off)", "envs": 1, "steps_per_s": dm},
        {"what": "TorchRL tracking env, rollout", "envs": 1, "steps_per_s": single},
        {"what": "TorchRL machinery alone (same keys, recorded step)", "envs": 1, "steps_per_s": floor},
        {"what": "TorchRL tracking env, rollout", "envs": args.batch, "steps_per_s": batched},
        {"what": "ego + exo render, 224x224 (ms per pair)", "envs": 1, "steps_per_s": render_ms},
    ]
    notes = [f"training env: {figures['train_num_envs']} envs, physics every {figures['train_timestep']} s, "
             f"{figures['train_physics_threads']} physics threads; train_env_ratio = training env / the same "
             "physics bare (replayed from the env's own states)",
             "1 torch thread; the batched env steps its physics on os.cpu_count() threads (MuJoCo releases the GIL); "
             "single-env figures: physics at 1 kHz, policy at 50 Hz; ratio = TorchRL single env / bare loop",
             "ratio_ceiling = the ratio an env with free observations, rewards and wrappers would reach: bare loop "
             "+ TorchRL's own per-step cost"]
    return BenchResult(figures=figures, rows=rows, notes=notes)
