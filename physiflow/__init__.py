"""physiflow: PhysiFlow (physics-aware humanoid whole-body VLA) for the Unitree G1 as TorchRL components."""

__version__ = "0.1.0"
