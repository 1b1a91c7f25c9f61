"""Motion data: clips, file formats, the motion library, task definitions and the task-motion synthesizer."""

from physiflow.motion.clip import MotionClip
from physiflow.motion.io import read_clips, read_csv, read_npz, read_pkl, write_csv, write_npz, write_pkl
from physiflow.motion.library import MotionLibrary
from physiflow.motion.quality import QualityLimits, QualityReport, check_motion
from physiflow.motion.synth import SynthesizedMotion, synthesize
from physiflow.motion.tasks import TASK_LABELS, TASKS, evaluate_task, instruction_for

__all__ = [
    "TASKS",
    "TASK_LABELS",
    "MotionClip",
    "MotionLibrary",
    "QualityLimits",
    "QualityReport",
    "SynthesizedMotion",
    "check_motion",
    "evaluate_task",
    "instruction_for",
    "read_clips",
    "read_csv",
    "read_npz",
    "read_pkl",
    "synthesize",
    "write_csv",
    "write_npz",
    "write_pkl",
]
