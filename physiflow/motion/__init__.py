"""Motion data: clips, file formats, the motion library, task definitions and the task-motion synthesizer."""

from physiflow.motion.clip import MotionClip
from physiflow.motion.io import read_clips, read_csv, read_npz, read_pkl, write_csv, write_npz, write_pkl
from physiflow.motion.library import MotionLibrary
from physiflow.motion.quality import QualityLimits, QualityReport, check_motion
from physiflow.motion.synth import SynthesizedMotion, synthesize
from physiflow.motion.tasks import (
    NUM_TASKS,
    TASK_LABELS,
    TASK_SPECS,
    TASKS,
    TaskSpec,
    evaluate_task,
    instruction_for,
    task_id,
    task_spec,
)

__all__ = [
    "NUM_TASKS",
    "TASKS",
    "TASK_LABELS",
    "TASK_SPECS",
    "MotionClip",
    "MotionLibrary",
    "QualityLimits",
    "QualityReport",
    "SynthesizedMotion",
    "TaskSpec",
    "check_motion",
    "evaluate_task",
    "instruction_for",
    "read_clips",
    "read_csv",
    "read_npz",
    "read_pkl",
    "synthesize",
    "task_id",
    "task_spec",
    "write_csv",
    "write_npz",
    "write_pkl",
]
