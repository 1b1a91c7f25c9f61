"""The nine tasks of the paper as one registry: a :class:`TaskSpec` per task (id, label, instructions, props,
goal point, success predicate); the motion synthesizer registers each task's generator beside it
(:func:`physiflow.motion.synth.synthesizer`), so a tenth task is one record plus its synthesizer.

A predicate judges a *trajectory* (a :class:`~physiflow.motion.MotionClip`: synthesized, played back
or recorded from simulation) against the task's metadata, so the same code checks the synthesizer's
own motions and, later, what the robot did in the scene.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from physiflow.motion.clip import MotionClip
from physiflow.motion.kinematics import PELVIS_SEAT_OFFSET
from physiflow.robot.conventions import wrap_angle
from physiflow.robot.g1 import G1_BODY_NAMES

TOLERANCES = {"position_m": 0.3, "angle_deg": 10.0, "seat_height_m": 0.04, "seat_xy_m": 0.15, "circle_deg": 330.0}
TURN_LEFT_RANGE_DEG = (60.0, 120.0)
"""How far "turn left" turns: the synthesizer draws the angle in this range, and any turn in it (within the
angle tolerance) succeeds; the instruction names no angle, so no policy can be held to the drawn one."""
WALK_FORWARD_RANGE_M = (1.5, 4.0)
"""How far "walk forward" walks, in the same sense (drawn by the synthesizer, accepted by the predicate)."""


def instruction_for(task: str, rng: np.random.Generator, **words: str) -> str:
    """One phrasing of ``task``'s instruction chosen by ``rng``, filled with ``words`` (color, item, side)."""
    phrasings = task_spec(task).phrasings
    return phrasings[int(rng.integers(len(phrasings)))].format(**words)


def check_task(task: str) -> None:
    if task not in TASK_SPECS:
        raise ValueError(f"unknown task {task!r}; expected one of {list(TASK_SPECS)}")


def _yaw_change(clip: MotionClip) -> float:
    return float(np.unwrap(clip.heading)[-1] - clip.heading[0])


def _final_distance(clip: MotionClip, meta: Mapping[str, Any]) -> dict[str, float]:
    distance = float(np.linalg.norm(clip.root_pos[-1, :2] - np.asarray(meta["target_position"])))
    return {"final_distance_m": distance, "success": distance <= TOLERANCES["position_m"]}


def _outside(value: float, low: float, high: float) -> float:
    """How far ``value`` lies outside ``[low, high]`` (0 inside)."""
    return max(low - value, 0.0, value - high)


def _turned_around(clip: MotionClip, meta: Mapping[str, Any]) -> dict[str, float]:
    error = math.degrees(abs(abs(_yaw_change(clip)) - math.pi))  # either way round
    return {"turn_error_deg": error, "success": error <= TOLERANCES["angle_deg"]}


def _turned_left(clip: MotionClip, meta: Mapping[str, Any]) -> dict[str, float]:
    error = _outside(math.degrees(_yaw_change(clip)), *TURN_LEFT_RANGE_DEG)
    return {"turn_error_deg": error, "success": error <= TOLERANCES["angle_deg"]}


def _seated(clip: MotionClip, meta: Mapping[str, Any]) -> dict[str, float]:
    height_error = abs(float(clip.root_pos[-1, 2]) - (meta["seat_height"] + PELVIS_SEAT_OFFSET))
    xy_error = float(np.linalg.norm(clip.root_pos[-1, :2] - np.asarray(meta["seat_position"])))
    ok = height_error <= TOLERANCES["seat_height_m"] and xy_error <= TOLERANCES["seat_xy_m"]
    return {"seat_height_error_m": height_error, "seat_xy_error_m": xy_error, "success": ok}


def _circled(clip: MotionClip, meta: Mapping[str, Any]) -> dict[str, float]:
    rel = clip.root_pos[:, :2] - np.asarray(meta["item_position"])
    radius = np.linalg.norm(rel, axis=1)
    near = radius <= meta["radius"] + TOLERANCES["position_m"]
    angles = np.unwrap(np.arctan2(rel[:, 1], rel[:, 0]))
    swept = math.degrees(float(np.ptp(angles[near]))) if near.any() else 0.0
    swept += math.degrees(abs(meta.get("progress_before", (0.0, 0.0))[1]))  # a loop resumed part of the way round
    return {"swept_deg": swept, "success": swept >= TOLERANCES["circle_deg"]}


def _stood_up(clip: MotionClip, meta: Mapping[str, Any]) -> dict[str, float]:
    height = float(clip.root_pos[-1, 2])
    return {"final_pelvis_height_m": height, "success": height >= meta["stand_height"] - 0.04}


def _walked(clip: MotionClip, meta: Mapping[str, Any]) -> dict[str, float]:
    direction = np.array([math.cos(meta["direction"]), math.sin(meta["direction"])])
    travelled = float((clip.root_pos[-1, :2] - clip.root_pos[0, :2]) @ direction)
    error = _outside(travelled, *WALK_FORWARD_RANGE_M)
    return {"travelled_m": travelled, "distance_error_m": error, "success": error <= TOLERANCES["position_m"]}


def _arm_raised(clip: MotionClip, meta: Mapping[str, Any]) -> dict[str, float]:
    hand = G1_BODY_NAMES.index(f"{meta['side']}_wrist_yaw_link")
    torso = G1_BODY_NAMES.index("torso_link")
    margin = float(clip.body_pos[-1, hand, 2] - (clip.body_pos[-1, torso, 2] + 0.40))  # hand above the head
    return {"hand_above_head_m": margin, "success": margin > 0.0}


GOAL_TURN_RADIUS_M = 1.0
"""A turn's goal point lies this far from the start along the heading the turn ends at."""


def _target(meta: Mapping[str, Any]) -> np.ndarray:
    return np.asarray(meta["target_position"], dtype=float)


def _seat(meta: Mapping[str, Any]) -> np.ndarray:
    return np.asarray(meta["seat_position"], dtype=float)


def _item(meta: Mapping[str, Any]) -> np.ndarray:
    return np.asarray(meta["item_position"], dtype=float)


def _turn_point(meta: Mapping[str, Any]) -> np.ndarray:
    angle = float(meta["turn_angle"])
    return GOAL_TURN_RADIUS_M * np.array([math.cos(angle), math.sin(angle)])


Predicate = Callable[[MotionClip, Mapping[str, Any]], dict[str, float]]


@dataclass(frozen=True)
class TaskSpec:
    """One task: everything but its motion synthesizer (registered by :mod:`physiflow.motion.synth`).

    Attributes:
        name: the task's name.
        task_id: its stable integer id (``"task_id"`` in the envs and datasets, the CVAE's class index).
        label: the name in tables (the paper's Table II).
        phrasings: instruction templates (``{color}``, ``{item}``, ``{side}`` filled from the motion).
        predicate: ``predicate(trajectory, metadata) -> {errors..., "success": bool}``.
        goal: ``goal(metadata) -> [2]`` world point the task leads to, or ``None`` (no goal in the plane).
        props: scene objects the task needs: ``"chair"`` (its motion sits on or stands up from the seat,
            the clip carries its :class:`~physiflow.motion.clip.Seat`) and ``"item"`` (a coloured item at
            ``metadata["item_position"]``).
        progress: what measures how far the task has gone, read off the goal in the robot's heading frame
            (:func:`remaining`): ``"distance"`` (to the goal), ``"turn"`` (the heading still to turn) or
            ``None``.
    """

    name: str
    task_id: int
    label: str
    phrasings: tuple[str, ...]
    predicate: Predicate
    goal: Callable[[Mapping[str, Any]], np.ndarray] | None = None
    props: tuple[str, ...] = ()
    progress: str | None = None

    def __post_init__(self):
        unknown = set(self.props) - {"chair", "item"}
        if unknown:
            raise ValueError(f"task {self.name!r}: unknown props {sorted(unknown)}; expected 'chair' or 'item'")
        if self.progress not in PROGRESS_KINDS:
            raise ValueError(f"task {self.name!r}: progress must be one of {list(PROGRESS_KINDS)}, got "
                             f"{self.progress!r}")

    @property
    def seated(self) -> bool:
        """Whether the task's motion sits on or stands up from a chair."""
        return "chair" in self.props

    @property
    def walks_to_object(self) -> bool:
        """Whether the task is a walk to an object in the scene (the item or chair its instruction names)."""
        return bool(self.props) and self.progress == "distance"


PROGRESS_KINDS = ("distance", "turn", None)


def remaining(kind: str, goal_heading: np.ndarray) -> np.ndarray:
    """How much of a task is left, from its goal point in the robot's heading frame ``goal_heading [..., 2]``:
    ``"distance"``, its norm (m); ``"turn"``, its bearing (rad; a turn's goal lies along the final heading)."""
    if kind == "distance":
        return np.linalg.norm(goal_heading, axis=-1)
    if kind == "turn":
        return np.arctan2(goal_heading[..., 1], goal_heading[..., 0])
    raise ValueError(f"unknown progress kind {kind!r}; expected 'distance' or 'turn'")


_NAVIGATION = ("walk to the {color} {item}", "go to the {color} {item}")
TASK_SPECS: Mapping[str, TaskSpec] = {spec.name: spec for spec in (
    TaskSpec("navigation_long", 0, "Navigation (long)", (*_NAVIGATION, "head over to the {color} {item}",
             "make your way to the {color} {item}", "approach the {color} {item}"), _final_distance, _target,
             ("item",), "distance"),
    TaskSpec("navigation_short", 1, "Navigation (short)", (*_NAVIGATION, "step over to the {color} {item}",
             "move to the {color} {item}", "approach the {color} {item}"), _final_distance, _target, ("item",),
             "distance"),
    TaskSpec("navigate_sit", 2, "Nav & Sit", ("walk to the {color} chair and sit down",
             "go and sit on the {color} chair", "take a seat on the {color} chair",
             "sit down on the {color} chair"), _seated, _seat, ("chair",), "distance"),
    TaskSpec("navigate_circle", 3, "Nav & Circle", ("walk around the {color} {item}", "circle the {color} {item}",
             "go to the {color} {item} and walk around it", "make a loop around the {color} {item}"), _circled,
             _item, ("item",), "distance"),
    TaskSpec("stand_up", 4, "Stand up", ("stand up", "get up from the chair", "rise from your seat",
             "stand up from the {color} chair"), _stood_up, _seat, ("chair",)),
    TaskSpec("locomotion", 5, "Locomotion", ("walk forward", "walk straight ahead", "take a few steps forward",
             "move forward"), _walked, _target, (), "distance"),
    TaskSpec("turn_around", 6, "Turn around", ("turn around", "turn to face the other way", "do an about-face",
             "turn back"), _turned_around, _turn_point, (), "turn"),
    TaskSpec("turn_left", 7, "Turn left", ("turn left", "rotate to your left", "face to the left",
             "turn to your left"), _turned_left, _turn_point, (), "turn"),
    TaskSpec("raise_arm", 8, "Raise arm", ("raise your {side} arm", "lift your {side} hand up",
             "put your {side} arm up", "raise your {side} hand"), _arm_raised),
)}  # fmt: skip
"""The task registry, by name, in the order of the paper's Table II."""

TASKS: tuple[str, ...] = tuple(sorted(TASK_SPECS, key=lambda name: TASK_SPECS[name].task_id))
"""Task names by id (the order of the paper's Table II)."""
TASK_LABELS: Mapping[str, str] = {name: spec.label for name, spec in TASK_SPECS.items()}
NUM_TASKS = len(TASKS)
if [TASK_SPECS[name].task_id for name in TASKS] != list(range(NUM_TASKS)):
    raise RuntimeError("task ids must be 0..N-1, one per task")


def task_spec(task: str) -> TaskSpec:
    """The registry record of ``task`` (a ``ValueError`` naming the known tasks otherwise)."""
    check_task(task)
    return TASK_SPECS[task]


def task_id(task: str) -> int:
    """``task``'s stable integer id."""
    return task_spec(task).task_id


def task_goal(task: str, metadata: Mapping[str, Any]) -> np.ndarray | None:
    """Where ``task`` leads, as a world point ``[2]`` (the motions start at the origin facing +x):

    the target position for navigation and walking, the seat for sitting and standing up, the item for
    circling, and for a turn the point :data:`GOAL_TURN_RADIUS_M` along the final heading. ``None`` for a task
    with no goal in the plane (``raise_arm``).
    """
    goal = task_spec(task).goal
    return None if goal is None else goal(metadata)


def goal_in_heading_frame(goal: np.ndarray, root_pos: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """The world point ``goal [2]`` (or one per frame, ``[T, 2]``) seen from each frame's robot: ``[T, 2]`` in its
    heading frame (x forward, y left), from root positions ``[T, >=2]`` and headings ``[T]`` (rad)."""
    rel = np.asarray(goal, dtype=float) - root_pos[:, :2]
    c, s = np.cos(heading), np.sin(heading)
    return np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]], axis=1)


def evaluate_task(task: str, trajectory: MotionClip, metadata: Mapping[str, Any]) -> dict[str, float]:
    """Task-specific errors and a ``success`` flag for ``trajectory`` (see :data:`TOLERANCES`)."""
    return task_spec(task).predicate(trajectory, metadata)


ORACLE_DIM = NUM_TASKS + 6
"""Width of :func:`task_oracle`'s features."""
ORACLE_GOAL, ORACLE_HAS_GOAL, ORACLE_SIDE = slice(NUM_TASKS, NUM_TASKS + 2), NUM_TASKS + 2, NUM_TASKS + 3
ORACLE_FACING = slice(NUM_TASKS + 4, NUM_TASKS + 6)
"""Where :func:`task_oracle`'s features hold the goal, whether there is one, the side and the chair's facing
(the task's one-hot comes first)."""


ORACLE_SIDED = ("raise_arm", "navigate_circle")
"""The tasks whose :func:`task_oracle` features hold a side (the arm named; the circling direction)."""


def _oracle_sign(task: str, metadata: Mapping[str, Any]) -> float:
    if task == "raise_arm":
        return 1.0 if metadata["side"] == "left" else -1.0
    return float(metadata["direction"]) if task == "navigate_circle" else 0.0


ORACLE_PROGRESS = slice(ORACLE_DIM, ORACLE_DIM + 2)
PROGRESS_ORACLE_DIM = ORACLE_DIM + 2
"""With ``progress`` (:func:`task_oracle`), the features end with the task's progress since the instruction:
the heading turned (unwrapped, in half turns: rad / pi) and, for a task that circles its goal
(:data:`ORACLE_CIRCLING`), the angle swept around the goal (unwrapped, in turns: rad / 2 pi). A real robot knows
both from its odometry (:func:`~physiflow.modules.chunking.odometry`) and the goal: they tell a planner how much of
a turn or a loop is done, where its pose and the goal in its heading frame look the same at every phase."""
ORACLE_CIRCLING = ("navigate_circle",)
"""The tasks whose progress features hold the angle swept around the goal."""


def _unwrapped_change(angles: np.ndarray) -> np.ndarray:
    """``[T]`` each angle's change since the first, unwrapped (consecutive angles less than pi apart)."""
    return np.concatenate([[0.0], np.cumsum(wrap_angle(np.diff(angles)))])


def progress_oracle(task: str, goal: np.ndarray | None, root_pos: np.ndarray, heading: np.ndarray, *,
                    before: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """``[T, 2]``: the task's progress since the first of root positions ``[T, >=2]`` and headings ``[T]`` (rad),
    where the instruction was given (:data:`PROGRESS_ORACLE_DIM`): the heading turned / pi and, for a circling
    task, the angle swept around ``goal [2]`` (world) / 2 pi (0 for the others). ``before`` (heading turned,
    angle swept; rad) is the progress at the first frame, for a motion that resumes a task part-way (the
    synthesizer's ``resume``)."""
    progress = np.zeros((len(heading), 2))
    progress[:, 0] = (before[0] + _unwrapped_change(np.asarray(heading, dtype=float))) / math.pi
    if task in ORACLE_CIRCLING:
        around = np.asarray(root_pos, dtype=float)[:, :2] - goal
        progress[:, 1] = (before[1] + _unwrapped_change(np.arctan2(around[:, 1], around[:, 0]))) / (2 * math.pi)
    return progress


def task_oracle(task: str, metadata: Mapping[str, Any], root_pos: np.ndarray, heading: np.ndarray, *,
                goal_offset: np.ndarray | None = None, progress: bool = False) -> np.ndarray:
    """What a perfect intent knows at each frame, ``[T, ORACLE_DIM]`` from root positions ``[T, >=2]`` and
    headings ``[T]`` (rad): the task (one-hot, :data:`TASKS` order), its goal point in the robot's heading frame
    (:func:`task_goal`, :func:`goal_in_heading_frame`; zeros for a task without one) and whether it has one,
    the side the instruction names (raise arm: +1 left, -1 right; circling: its direction; otherwise 0), and
    the chair's facing in the heading frame (cos, sin; zeros without a chair).

    ``goal_offset [2]`` (m, world) moves the goal: an intent that places it that far off. With ``progress``,
    ``[T, PROGRESS_ORACLE_DIM]``: the task's progress since the first frame follows (:func:`progress_oracle`;
    plus ``metadata["progress_before"]`` where a motion resumes the task part-way).

    A planner conditioned on these features, recomputed from where the robot is, shows what the planner can do
    when the intent holds the goal exactly (``examples/planner_oracle.py``)."""
    heading = np.asarray(heading, dtype=float)
    features = np.zeros((len(heading), ORACLE_DIM))
    features[:, task_id(task)] = 1.0
    goal = task_goal(task, metadata)
    if goal is not None:
        goal = goal if goal_offset is None else goal + np.asarray(goal_offset, dtype=float)
        features[:, ORACLE_GOAL] = goal_in_heading_frame(goal, np.asarray(root_pos), heading)
        features[:, ORACLE_HAS_GOAL] = 1.0
    features[:, ORACLE_SIDE] = _oracle_sign(task, metadata)
    if task_spec(task).seated:
        relative = float(metadata["chair_yaw"]) - heading
        features[:, ORACLE_FACING] = np.stack([np.cos(relative), np.sin(relative)], axis=1)
    if progress:
        before = tuple(metadata.get("progress_before", (0.0, 0.0)))
        features = np.concatenate([features, progress_oracle(task, goal, root_pos, heading, before=before)], axis=1)
    return features
