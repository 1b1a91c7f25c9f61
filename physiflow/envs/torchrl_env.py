"""``DMControlBatchEnv``: a batch of dm_control G1 environments as one TorchRL ``EnvBase`` (the scenes; the
tracking task has its own batched env, :class:`~physiflow.envs.TrackingEnv`).

The N environments step in-process on worker threads (each one's physics steps run in C inside ``mj_step``,
which releases the GIL). The observations are packed into one buffer and handed to TorchRL as one TensorDict
``[N]``. TorchRL's partial steps are supported: with a ``"_step"`` mask in the input only those envs step (an
evaluation stops the envs whose episode is over); the others keep their last outputs. Observation names of
the dm_control task with ``/`` become nested keys (``"observation/proprio"`` -> ``("observation",
"proprio")``); string observations (the instruction) become non-tensor entries. Partial resets follow
TorchRL's ``"_reset"`` mask.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor

import dm_env
import numpy as np
import torch
from dm_env import specs as dm_specs
from tensordict import NonTensorData, NonTensorStack, TensorDict
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase


def _nested(name: str) -> tuple[str, ...]:
    return tuple(name.split("/"))


def _insert(tree: dict, key: tuple[str, ...], value) -> None:
    for part in key[:-1]:
        tree = tree.setdefault(part, {})
    tree[key[-1]] = value


class DMControlBatchEnv(EnvBase):
    """TorchRL view of ``num_envs`` dm_control environments made by ``factory(seed)``.

    Args:
        factory: builds one ``dm_env.Environment`` from an integer seed, which seeds its task's ``random``
            (re-seeding sets that alone).
        num_envs: batch size.
        seed: env ``i`` is built with seed ``seed + i``.
        device: device of the output tensors.
        num_threads: worker threads stepping the envs; MuJoCo releases the GIL inside ``mj_step``, so
            the physics of different envs runs in parallel (default: ``min(num_envs, os.cpu_count())``).
            Env ``i`` always runs (steps, resets, renders) on worker ``i % num_threads``: an OpenGL
            context may be current in one thread only.
    """

    def __init__(self, factory: Callable[[int], dm_env.Environment], *, num_envs: int = 1, seed: int = 0,
                 device: str | torch.device = "cpu", num_threads: int | None = None):
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        threads = min(num_envs, os.cpu_count() or 1) if num_threads is None else num_threads
        self._workers = [ThreadPoolExecutor(1) for _ in range(threads)] if threads > 1 else []
        self.envs = [factory(seed + i) for i in range(num_envs)]
        self._last = [t.observation for t in self._on_workers(lambda env, _: env.reset())]
        self._flags = np.zeros((num_envs, 2), dtype=bool)  # each env's last (terminated, truncated)
        first = self._last[0]
        self._text = [k for k, v in first.items() if np.asarray(v).dtype.kind in "OUS"]
        self._names = [k for k in first if k not in self._text]
        self._make_specs(first)
        floats = [n for n in self._names if np.asarray(first[n]).dtype.kind == "f"]
        self._other = [n for n in self._names if n not in floats]
        sizes = [np.asarray(first[n]).size for n in floats]
        offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
        self._flat_layout = [(n, int(a), int(b)) for n, a, b in zip(floats, offsets[:-1], offsets[1:], strict=True)]
        self._flat_names = [name for name, _, _ in self._flat_layout]
        self._flat_shapes = [np.asarray(first[n]).shape for n in floats]
        self._flat_size = int(offsets[-1])

    # ----------------------------------------------------------------- specs
    def _make_specs(self, observation: dict) -> None:
        n = self.batch_size
        entries = {}
        for name in self._names:
            value = np.asarray(observation[name])
            if value.dtype == np.uint8:
                entries[_nested(name)] = Bounded(0, 255, shape=(*n, *value.shape), dtype=torch.uint8,
                                                 device=self.device)
            elif value.dtype == np.bool_:
                entries[_nested(name)] = Categorical(2, shape=(*n, *value.shape), dtype=torch.bool, device=self.device)
            elif value.dtype.kind == "i":
                entries[_nested(name)] = Unbounded(shape=(*n, *value.shape), dtype=torch.int64, device=self.device)
            else:
                entries[_nested(name)] = Unbounded(shape=(*n, *value.shape), dtype=torch.float32, device=self.device)
        for name in self._text:
            entries[_nested(name)] = NonTensor(shape=n, device=self.device, example_data="")
        entries[("diverged",)] = Categorical(2, shape=(*n, 1), dtype=torch.bool, device=self.device)
        spec = Composite(shape=n, device=self.device)
        for key, leaf in entries.items():
            spec[key] = leaf
        self.observation_spec = spec
        dm_action = self.envs[0].action_spec()
        self._action_size = int(dm_action.shape[0])
        if isinstance(dm_action, dm_specs.BoundedArray):
            low, high = (torch.as_tensor(np.broadcast_to(b, dm_action.shape).copy(), dtype=torch.float32)
                         for b in (dm_action.minimum, dm_action.maximum))
            self.action_spec = Bounded(low.expand(*n, -1), high.expand(*n, -1), shape=(*n, self._action_size),
                                       dtype=torch.float32, device=self.device)
        else:
            self.action_spec = Unbounded(shape=(*n, self._action_size), dtype=torch.float32, device=self.device)
        self.reward_spec = Unbounded(shape=(*n, 1), dtype=torch.float32, device=self.device)
        flag = Categorical(2, shape=(*n, 1), dtype=torch.bool, device=self.device)
        self.done_spec = Composite(done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=n,
                                   device=self.device)

    # ----------------------------------------------------------------- helpers
    def _on_workers(self, fn, args=None, only=None) -> list:
        """``fn(env_i, args[i])`` for every env (or the envs where ``only`` is true, in index order), each env
        on its own worker; the results in the same order. Each worker gets its envs in one call (one thread
        hand-off per worker and step, not per env)."""
        args = [None] * len(self.envs) if args is None else list(args)
        chosen = [i for i in range(len(self.envs)) if only is None or only[i]]
        if not self._workers:
            return [fn(self.envs[i], args[i]) for i in chosen]
        count = len(self._workers)
        groups = [[i for i in chosen if i % count == w] for w in range(count)]
        futures = [worker.submit(lambda group: [fn(self.envs[i], args[i]) for i in group], group)
                   for worker, group in zip(self._workers, groups, strict=True) if group]
        results = dict(zip((i for group in groups for i in group), (r for f in futures for r in f.result()),
                           strict=True))
        return [results[i] for i in chosen]

    def _gather(self, observations: Sequence[dict], diverged: Sequence[bool]) -> TensorDict:
        """One TensorDict [N] from N observation dicts (copied out of the envs' buffers).

        Float entries are packed into one buffer and converted once; the TensorDict holds views of it.
        """
        names = self._flat_names
        flat = np.array([np.concatenate([obs[name].reshape(-1) for name in names]) for obs in observations],
                        dtype=np.float32)
        buffer = torch.from_numpy(flat).to(self.device)
        tree: dict = {}
        for (name, start, stop), shape in zip(self._flat_layout, self._flat_shapes, strict=True):
            _insert(tree, _nested(name), buffer[:, start:stop].view(len(observations), *shape))
        for name in self._other:
            stacked = np.stack([o[name] for o in observations])
            _insert(tree, _nested(name), torch.from_numpy(stacked.astype(np.int64) if stacked.dtype.kind == "i"
                                                          else stacked).to(self.device))
        for name in self._text:
            texts = NonTensorStack(*(NonTensorData(str(np.asarray(o[name]).item())) for o in observations),
                                   batch_size=self.batch_size)
            _insert(tree, _nested(name), texts)
        tree["diverged"] = torch.from_numpy(np.array(diverged, dtype=bool)[:, None]).to(self.device)
        return TensorDict(tree, batch_size=self.batch_size, device=self.device)

    def _diverged(self) -> list[bool]:
        return [bool(getattr(env.task, "diverged", False)) for env in self.envs]

    # ----------------------------------------------------------------- EnvBase
    def _reset(self, tensordict: TensorDict | None = None, **kwargs) -> TensorDict:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict["_reset"].reshape(-1).cpu().numpy()
        chosen = range(len(self.envs)) if mask is None else np.flatnonzero(mask)
        for i, timestep in zip(chosen, self._on_workers(lambda env, _: env.reset(), only=mask), strict=True):
            self._last[i] = timestep.observation
            self._flags[i] = False
        out = self._gather(self._last, self._diverged())
        done = torch.zeros((*self.batch_size, 1), dtype=torch.bool, device=self.device)
        out.update({"done": done, "terminated": done.clone(), "truncated": done.clone()})
        return out

    def _step(self, tensordict: TensorDict) -> TensorDict:
        action = tensordict["action"]
        expected = (*self.batch_size, self._action_size)
        if action.shape != expected:
            raise ValueError(f"key 'action' must have shape {expected}, got {tuple(action.shape)}")
        actions = action.detach().cpu().to(torch.float64).numpy()
        if not np.isfinite(actions).all():
            bad = np.flatnonzero(~np.isfinite(actions).all(axis=-1)).tolist()
            raise ValueError(f"key 'action' holds non-finite values for envs {bad}")
        stepping = tensordict.get("_step", None)  # torchrl's partial steps: the other envs stay as they are
        stepping = None if stepping is None else stepping.reshape(-1).cpu().numpy()
        rewards = np.zeros(len(self.envs))
        terminated, truncated = self._flags[:, 0].copy(), self._flags[:, 1].copy()
        chosen = range(len(self.envs)) if stepping is None else np.flatnonzero(stepping)
        for i, timestep in zip(chosen, self._on_workers(lambda env, a: env.step(a), actions, only=stepping),
                               strict=True):
            self._last[i] = timestep.observation
            rewards[i] = timestep.reward or 0.0
            terminated[i] = timestep.last() and timestep.discount == 0.0
            truncated[i] = timestep.last() and timestep.discount != 0.0
        self._flags = np.stack([terminated, truncated], axis=-1)
        out = self._gather(self._last, self._diverged())
        flags = torch.from_numpy(np.stack([terminated, truncated, terminated | truncated], axis=-1)).to(self.device)
        out.update({"reward": torch.from_numpy(rewards[:, None]).to(self.device, torch.float32),
                    "terminated": flags[:, 0:1], "truncated": flags[:, 1:2], "done": flags[:, 2:3]})
        return out

    def close(self, *, raise_if_closed: bool = True) -> None:
        """Free each env's renderer on its own worker thread, then stop the workers."""
        self._on_workers(lambda env, _: getattr(env.task, "close_renderer", lambda: None)())
        for worker in self._workers:
            worker.shutdown()
        self._workers = []
        super().close(raise_if_closed=raise_if_closed)

    def _set_seed(self, seed: int | None) -> None:
        """Re-seed env ``i``'s task with ``seed + i`` (``task.random``, as torchrl's ``DMControlWrapper`` does;
        the same draws as a factory-built env of that seed) and start new episodes."""
        seed = 0 if seed is None else int(seed)
        for i, env in enumerate(self.envs):
            env.task.random.seed(seed + i)
        self._last = [t.observation for t in self._on_workers(lambda env, _: env.reset())]
        self._flags[:] = False
