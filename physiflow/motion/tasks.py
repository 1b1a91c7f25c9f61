"""The nine tasks of the paper, their instructions and their success predicates.

A predicate judges a *trajectory* (a :class:`~physiflow.motion.MotionClip`: synthesized, played back
or recorded from simulation) against the task's metadata, so the same code checks the synthesizer's
own motions and, later, what the robot did in the scene.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from physiflow.motion.clip import MotionClip
from physiflow.motion.kinematics import PELVIS_SEAT_OFFSET
from physiflow.robot.g1 import G1_BODY_NAMES

TASKS: tuple[str, ...] = (
    "navigation_long",
    "navigation_short",
    "navigate_sit",
    "navigate_circle",
    "stand_up",
    "locomotion",
    "turn_around",
    "turn_left",
    "raise_arm",
)
"""Task names in the order of the paper's Table II."""
SEATED_TASKS: tuple[str, ...] = ("navigate_sit", "stand_up")
"""The tasks whose motion sits on or stands up from a chair (their clips carry its :class:`Seat`)."""

TASK_LABELS: Mapping[str, str] = {
    "navigation_long": "Navigation (long)",
    "navigation_short": "Navigation (short)",
    "navigate_sit": "Nav & Sit",
    "navigate_circle": "Nav & Circle",
    "stand_up": "Stand up",
    "locomotion": "Locomotion",
    "turn_around": "Turn around",
    "turn_left": "Turn left",
    "raise_arm": "Raise arm",
}

PHRASINGS: Mapping[str, tuple[str, ...]] = {
    "navigation_long": ("walk to the {color} {item}", "go to the {color} {item}", "head over to the {color} {item}",
                        "make your way to the {color} {item}", "approach the {color} {item}"),
    "navigation_short": ("walk to the {color} {item}", "go to the {color} {item}", "step over to the {color} {item}",
                         "move to the {color} {item}", "approach the {color} {item}"),
    "navigate_sit": ("walk to the {color} chair and sit down", "go and sit on the {color} chair",
                     "take a seat on the {color} chair", "sit down on the {color} chair"),
    "navigate_circle": ("walk around the {color} {item}", "circle the {color} {item}",
                        "go to the {color} {item} and walk around it", "make a loop around the {color} {item}"),
    "stand_up": ("stand up", "get up from the chair", "rise from your seat", "stand up from the {color} chair"),
    "locomotion": ("walk forward", "walk straight ahead", "take a few steps forward", "move forward"),
    "turn_around": ("turn around", "turn to face the other way", "do an about-face", "turn back"),
    "turn_left": ("turn left", "rotate to your left", "face to the left", "turn to your left"),
    "raise_arm": ("raise your {side} arm", "lift your {side} hand up", "put your {side} arm up",
                  "raise your {side} hand"),
}

TOLERANCES = {"position_m": 0.3, "angle_deg": 10.0, "seat_height_m": 0.04, "seat_xy_m": 0.15, "circle_deg": 330.0}
TURN_LEFT_RANGE_DEG = (60.0, 120.0)
"""How far "turn left" turns: the synthesizer draws the angle in this range, and any turn in it (within the
angle tolerance) succeeds; the instruction names no angle, so no policy can be held to the drawn one."""
WALK_FORWARD_RANGE_M = (1.5, 4.0)
"""How far "walk forward" walks, in the same sense (drawn by the synthesizer, accepted by the predicate)."""


def instruction_for(task: str, rng: np.random.Generator, **words: str) -> str:
    """One phrasing of ``task``'s instruction chosen by ``rng``, filled with ``words`` (color, item, side)."""
    check_task(task)
    template = PHRASINGS[task][int(rng.integers(len(PHRASINGS[task])))]
    return template.format(**words)


def check_task(task: str) -> None:
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; expected one of {list(TASKS)}")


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


SUCCESS: Mapping[str, Callable[[MotionClip, Mapping[str, Any]], dict[str, float]]] = {
    "navigation_long": _final_distance,
    "navigation_short": _final_distance,
    "navigate_sit": _seated,
    "navigate_circle": _circled,
    "stand_up": _stood_up,
    "locomotion": _walked,
    "turn_around": _turned_around,
    "turn_left": _turned_left,
    "raise_arm": _arm_raised,
}


GOAL_TURN_RADIUS_M = 1.0
"""A turn's goal point lies this far from the start along the heading the turn ends at."""


def task_goal(task: str, metadata: Mapping[str, Any]) -> np.ndarray | None:
    """Where ``task`` leads, as a world point ``[2]`` (the motions start at the origin facing +x):

    the target position for navigation and walking, the seat for sitting and standing up, the item for
    circling, and for a turn the point :data:`GOAL_TURN_RADIUS_M` along the final heading. ``None`` for a task
    with no goal in the plane (``raise_arm``).
    """
    check_task(task)
    if task in ("navigation_long", "navigation_short", "locomotion"):
        return np.asarray(metadata["target_position"], dtype=float)
    if task in SEATED_TASKS:
        return np.asarray(metadata["seat_position"], dtype=float)
    if task == "navigate_circle":
        return np.asarray(metadata["item_position"], dtype=float)
    if task in ("turn_around", "turn_left"):
        angle = float(metadata["turn_angle"])
        return GOAL_TURN_RADIUS_M * np.array([math.cos(angle), math.sin(angle)])
    return None


def goal_in_heading_frame(goal: np.ndarray, root_pos: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """The world point ``goal [2]`` seen from each frame's robot: ``[T, 2]`` in its heading frame (x forward,
    y left), from root positions ``[T, >=2]`` and headings ``[T]`` (rad)."""
    rel = np.asarray(goal, dtype=float)[None, :] - root_pos[:, :2]
    c, s = np.cos(heading), np.sin(heading)
    return np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]], axis=1)


def evaluate_task(task: str, trajectory: MotionClip, metadata: Mapping[str, Any]) -> dict[str, float]:
    """Task-specific errors and a ``success`` flag for ``trajectory`` (see :data:`TOLERANCES`)."""
    check_task(task)
    return SUCCESS[task](trajectory, metadata)
