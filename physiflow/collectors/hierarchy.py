"""Picklable environment factories for running a ``HierarchicalPolicy`` in torchrl collectors.

``MultiSyncCollector``/``MultiAsyncCollector`` (and torchrl's distributed collectors) build the environment
in each worker process from a picklable callable: ``functools.partial(hierarchical_scene_env, config=...,
**scene_kwargs)`` is one.
"""

from __future__ import annotations

from torchrl.envs import TransformedEnv

from physiflow.envs import make_env
from physiflow.modules.hierarchy import HierarchyConfig, hierarchical_env


def hierarchical_scene_env(*, config: HierarchyConfig | None = None, num_envs: int = 1, seed: int = 0,
                           **scene_kwargs) -> TransformedEnv:
    """A scene env (``make_env("scene", ...)``) with ``InitTracker`` and the hierarchy's state primer."""
    env = make_env("scene", num_envs=num_envs, seed=seed, **scene_kwargs)
    return hierarchical_env(env, config or HierarchyConfig())
