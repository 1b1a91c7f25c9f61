"""physiflow: PhysiFlow (physics-aware humanoid whole-body VLA) for the Unitree G1 as TorchRL components.

Importing physiflow sets ``MUJOCO_GL=egl`` unless it is already set (headless rendering), before any of its
modules imports MuJoCo.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
