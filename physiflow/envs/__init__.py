"""dm_control-style G1 environments (motion tracking, VLA scenes) and their TorchRL wrapper.

Rendering is headless by default: importing physiflow sets ``MUJOCO_GL=egl`` unless it is already set.
"""

from physiflow.envs.base import ControlConfig, G1Environment, G1Task
from physiflow.envs.physics import G1Physics, build_physics
from physiflow.envs.randomization import NO_RANDOMIZATION, DomainRandomization
from physiflow.envs.suite import make_dm_env, make_env, tracking_env
from physiflow.envs.torchrl_env import DMControlBatchEnv
from physiflow.envs.tracking import KEY_BODIES, REWARD_TERMS, TrackingConfig, TrackingRewards, TrackingTask
from physiflow.envs.tracking_env import TrackingEnv

__all__ = [
    "KEY_BODIES",
    "NO_RANDOMIZATION",
    "REWARD_TERMS",
    "ControlConfig",
    "DMControlBatchEnv",
    "DomainRandomization",
    "G1Environment",
    "G1Physics",
    "G1Task",
    "TrackingConfig",
    "TrackingEnv",
    "TrackingRewards",
    "TrackingTask",
    "build_physics",
    "make_dm_env",
    "make_env",
    "tracking_env",
]
