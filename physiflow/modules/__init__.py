"""The brains as ``TensorDictModule``s."""

from physiflow.modules.normalization import RunningNorm
from physiflow.modules.tracker import MotionTracker, TrackerConfig

__all__ = ["MotionTracker", "RunningNorm", "TrackerConfig"]
