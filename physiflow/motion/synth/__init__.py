"""Synthesizer of task motions for the nine tasks (the built-in data of physiflow).

``synthesize(task, seed=..., **params)`` returns a :class:`SynthesizedMotion`: a 50 Hz
:class:`~physiflow.motion.MotionClip`, an instruction (one of several phrasings, chosen by the seed) and
the task metadata (target positions, item and seat poses, turn angles, arm side...). Parameters are
randomised from the seed; any of them can be fixed through ``params``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from physiflow.motion.clip import MotionClip, Seat
from physiflow.motion.kinematics import PELVIS_SEAT_OFFSET
from physiflow.motion.synth.builder import SEAT_TRANSFER_BACK, GaitParams, MotionBuilder
from physiflow.motion.tasks import (
    TASKS,
    TURN_LEFT_RANGE_DEG,
    WALK_FORWARD_RANGE_M,
    check_task,
    instruction_for,
    task_spec,
)

ITEMS = ("box", "ball", "bottle", "cone", "plant", "lamp", "bucket", "backpack")
COLORS = ("red", "green", "blue", "yellow", "orange", "purple", "white", "black")
MAX_IK_RESIDUAL = 1e-3
STOP_DISTANCE_RANGE_M = (0.45, 0.7)
"""How far short of its item a walk to an item stops (drawn uniformly)."""
SEAT_HEIGHT_RANGE_M = (0.3, 0.4)
"""The seats' heights (drawn uniformly)."""


STOPS_SHORT_OF_ITEM = ("navigation_long", "navigation_short")
"""The tasks whose walk ends at :func:`navigation_target` of their item (the others that walk to an object end at
it: the chair's seat, the item to circle)."""


def navigation_target(item: np.ndarray, stop_distance: float) -> np.ndarray:
    """Where a walk from the origin to ``item [..., 2]`` ends: ``stop_distance`` (m) short of it, on the line (an
    item at the origin itself stays there)."""
    item = np.asarray(item, dtype=float)
    return item - stop_distance * item / np.maximum(np.linalg.norm(item, axis=-1, keepdims=True), 1e-9)


@dataclass
class SynthesizedMotion:
    """A synthesized task motion: clip, instruction and metadata (JSON-serialisable values)."""

    clip: MotionClip
    instruction: str
    metadata: dict[str, Any] = field(default_factory=dict)


Generator = Callable[[np.random.Generator, dict[str, Any]], tuple[MotionBuilder, dict[str, Any]]]
SYNTHESIZERS: dict[str, Generator] = {}
"""Each task's motion generator ``(rng, params) -> (builder, metadata)``, registered with :func:`synthesizer`."""


def synthesizer(task: str) -> Callable[[Generator], Generator]:
    """Register the decorated function as the motion generator of ``task`` (a record of
    :data:`~physiflow.motion.tasks.TASK_SPECS`); it pops the parameters it knows from ``params``."""
    check_task(task)

    def register(fn: Generator) -> Generator:
        if task in SYNTHESIZERS:
            raise ValueError(f"task {task!r} already has a synthesizer ({SYNTHESIZERS[task].__name__})")
        SYNTHESIZERS[task] = fn
        return fn

    return register


def _gait(rng: np.random.Generator, params: dict[str, Any]) -> GaitParams:
    gait = GaitParams(
        step_length=rng.uniform(0.16, 0.25), step_time=rng.uniform(0.38, 0.46),
        double_support=rng.uniform(0.08, 0.14), clearance=rng.uniform(0.05, 0.08),
        pelvis_height=rng.uniform(0.74, 0.765), sway=rng.uniform(0.015, 0.03), arm_swing=rng.uniform(0.6, 1.1),
    )  # fmt: skip
    for f in fields(GaitParams):
        if f.name in params:
            setattr(gait, f.name, float(params.pop(f.name)))
    if gait.turn_pause < 0:
        raise ValueError(f"turn_pause must be >= 0 (s), got {gait.turn_pause}")
    return gait


def _bezier(start: np.ndarray, heading: float, end: np.ndarray, n: int = 64) -> np.ndarray:
    """Quadratic Bezier from ``start`` (tangent along ``heading``) to ``end``."""
    control = start + 0.5 * np.linalg.norm(end - start) * np.array([math.cos(heading), math.sin(heading)])
    s = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - s) ** 2 * start + 2 * (1 - s) * s * control + s**2 * end


def _check_within(value: float, upper: float, name: str, unit: str) -> float:
    """``value`` if it lies in [0, ``upper``), else a ``ValueError`` naming ``name`` and saying what it counts
    (``unit``)."""
    if not 0.0 <= value < upper:
        raise ValueError(f"{name} must lie in [0, {upper:g}) {unit}, got {value!r}")
    return value


def check_path_wander(degrees: float, *, name: str = "path_wander_deg") -> float:
    """``degrees`` if it is a valid ``path_wander_deg`` (in [0, 90)), else a ``ValueError`` naming ``name``."""
    return _check_within(degrees, 90.0, name, "degrees")


def _path_heading(rng, p) -> float:
    """The heading (rad) a walk to a goal starts along: straight ahead (0), or with ``path_wander_deg`` a heading
    drawn uniformly within that many degrees either side, so that mid-walk the goal is not always ahead."""
    wander = check_path_wander(float(p.pop("path_wander_deg", 0.0)))
    return math.radians(rng.uniform(-wander, wander)) if wander > 0 else 0.0


def check_circle_wobble(wobble: float, *, name: str = "circle_wobble") -> float:
    """``wobble`` if it is a valid ``circle_wobble`` (in [0, 0.5)), else a ``ValueError`` naming ``name``."""
    return _check_within(wobble, 0.5, name, "(a fraction of the radius)")


def check_loop_overshoot(turns: float, *, name: str = "loop_overshoot") -> float:
    """``turns`` if it is a valid ``loop_overshoot`` (in [0, 0.5) of a turn), else a ``ValueError`` naming
    ``name``."""
    return _check_within(turns, 0.5, name, "(a fraction of a turn)")


def check_approach_miss(metres: float, *, name: str = "approach_miss_m") -> float:
    """``metres`` if it is a valid ``approach_miss_m`` (in [0, 0.5)), else a ``ValueError`` naming ``name``."""
    return _check_within(metres, 0.5, name, "metres")


def _walk_to(b: MotionBuilder, rng, p, end: np.ndarray) -> None:
    """Walk from the origin to ``end [2]`` (:func:`_path_heading`'s start); with ``approach_miss_m`` the walk ends
    up to that far off it (uniform in the disc) and a shuffle (:meth:`MotionBuilder.step_to`) corrects it."""
    miss = check_approach_miss(float(p.pop("approach_miss_m", 0.0)))
    offset = np.zeros(2)
    if miss > 0:
        angle, radius = rng.uniform(0.0, 2 * math.pi), miss * math.sqrt(rng.uniform())
        offset = radius * np.array([math.cos(angle), math.sin(angle)])
    b.walk_path(_bezier(np.zeros(2), _path_heading(rng, p), end + offset), face_path=False)
    if miss > 0:
        b.step_to(end)


def _circle_path(rng, p, item: np.ndarray, radius: float, start_angle: float, direction: int, *,
                 swept_before: float = 0.0, resume_radius: float | None = None) -> np.ndarray:
    """``[P, 2]``: one loop around ``item`` from ``start_angle`` (rad) in ``direction`` (+1 counter-clockwise),
    at ``radius``; with ``circle_wobble`` the radius swells and shrinks ``k`` times (1-3) along the loop by up to
    that fraction, coming back to ``radius`` at its end, so that the item is not always square to the side; with
    ``loop_overshoot`` the loop goes on that fraction of a turn past where it started.

    A loop resumed with ``swept_before`` (rad) already swept keeps only the rest of it, and starts at
    ``resume_radius`` (m) from the item, easing onto the loop's radius within a quarter turn."""
    wobble = check_circle_wobble(float(p.pop("circle_wobble", 0.0)))
    end = 2 * math.pi * (1.0 + check_loop_overshoot(float(p.pop("loop_overshoot", 0.0))))
    count = max(8, math.ceil(73 * (end - swept_before) / (2 * math.pi)))
    swept = np.linspace(swept_before, end, count)
    radii = np.full_like(swept, radius)
    if wobble > 0:
        radii *= 1.0 + rng.uniform(-wobble, wobble) * np.sin(int(rng.integers(1, 4)) * swept)
    if resume_radius is not None:
        ease = np.clip((swept - swept_before) / min(math.pi / 2, 2 * math.pi - swept_before), 0.0, 1.0)
        radii += (resume_radius - radii[0]) * 0.5 * (1.0 + np.cos(math.pi * ease))
    angles = start_angle + direction * swept
    return item + radii[:, None] * np.stack([np.cos(angles), np.sin(angles)], axis=1)


def _face(builder: MotionBuilder, point: np.ndarray) -> None:
    c = builder.center
    builder.turn_in_place(_wrap(math.atan2(point[1] - c[1], point[0] - c[0]) - c[2]))


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def _polar(rng, distance: tuple[float, float], bearing_deg: float) -> tuple[np.ndarray, float, float]:
    d = rng.uniform(*distance)
    bearing = math.radians(rng.uniform(-bearing_deg, bearing_deg))
    return d * np.array([math.cos(bearing), math.sin(bearing)]), d, bearing


def _navigation(rng, p, distance: tuple[float, float], bearing_deg: float):
    item, _d, _ = _polar(rng, distance, bearing_deg)
    item = np.asarray(p.pop("item_position", item), dtype=float)
    stop = float(p.pop("stop_distance", rng.uniform(*STOP_DISTANCE_RANGE_M)))
    target = navigation_target(item, stop)
    b = MotionBuilder(gait=_gait(rng, p), rng=rng).idle(rng.uniform(0.3, 0.8))
    b.walk_path(_bezier(np.zeros(2), _path_heading(rng, p), target), face_path=False)
    _face(b, item)
    b.idle(rng.uniform(0.4, 0.8))
    meta = {"item_position": item.tolist(), "target_position": target.tolist(), "stop_distance": stop}
    return b, meta


@synthesizer("navigation_long")
def _nav_long(rng, p):
    return _navigation(rng, p, (3.0, 6.0), 45.0)


@synthesizer("navigation_short")
def _nav_short(rng, p):
    return _navigation(rng, p, (1.0, 2.5), 75.0)


@synthesizer("navigate_sit")
def _navigate_sit(rng, p):
    chair_center, _d, bearing = _polar(rng, (1.5, 4.0), 45.0)
    seat = float(p.pop("seat_height", rng.uniform(*SEAT_HEIGHT_RANGE_M)))
    # the chair faces back toward the start, give or take 50 degrees
    chair_yaw = float(p.pop("chair_yaw", _wrap(bearing + math.pi + math.radians(rng.uniform(-50, 50)))))
    seat_xy = np.asarray(p.pop("seat_position", chair_center), dtype=float)
    stand_xy = seat_xy + SEAT_TRANSFER_BACK * np.array([math.cos(chair_yaw), math.sin(chair_yaw)])
    if p.pop("resume", False):
        return _resumed_sit(rng, p, seat_xy, seat, chair_yaw, stand_xy)
    b = MotionBuilder(gait=_gait(rng, p), rng=rng).idle(rng.uniform(0.3, 0.8))
    _walk_to(b, rng, p, stand_xy)
    return _sit_at(b, rng, seat, chair_yaw, seat_xy, stand_xy)


def _sit_at(b: MotionBuilder, rng, seat: float, chair_yaw: float, seat_xy: np.ndarray, stand_xy: np.ndarray,
            **meta):
    """Turn to ``chair_yaw`` and sit on the seat (the end of nav & sit); ``(builder, metadata)``."""
    b.turn_in_place(_wrap(chair_yaw - b.center[2]))
    b.sit_down(seat, seconds=rng.uniform(1.6, 2.4)).idle(rng.uniform(0.5, 1.0))
    return b, {"seat_position": seat_xy.tolist(), "seat_height": seat, "chair_yaw": chair_yaw,
               "target_position": stand_xy.tolist(), **meta}


RESUME_NEAR_CHAIR_M = (0.0, 0.8)
"""How far from the spot in front of the chair a resumed nav & sit starts (drawn uniformly): from the spot itself,
where a planner that walked onto it still has to turn and sit."""
RESUME_CHAIR_HEADING_DEG = 90.0
"""How far a resumed nav & sit's start heading is off the direction to its spot (drawn uniformly either side)."""


def _into_start_frame(start: np.ndarray, heading: float):
    """The map of world points ``[..., 2]`` into the frame of a robot at ``start [2]`` heading ``heading`` (rad),
    where every motion starts (the origin, facing +x); yaws in that frame are the world's minus ``heading``."""
    rotation = np.array([[math.cos(heading), math.sin(heading)], [-math.sin(heading), math.cos(heading)]])
    return lambda point: (np.asarray(point, dtype=float) - start) @ rotation.T


def _resumed_sit(rng, p, seat_xy: np.ndarray, seat: float, chair_yaw: float, stand_xy: np.ndarray):
    """The end of the nav & sit episode laid out by ``seat_xy``, ``seat``, ``chair_yaw`` and ``stand_xy``, resumed
    from a standstill near the chair (:data:`RESUME_NEAR_CHAIR_M` from the spot, on the chair's open side, heading
    within :data:`RESUME_CHAIR_HEADING_DEG` of the spot): the states a planner reaches when its walk ends off the
    spot or it stops before turning. It steps onto the spot (a shuffle when near, a walk otherwise), turns and
    sits. The layout is moved into the motion's start frame; ``progress_before`` holds the heading turned so far
    (:func:`~physiflow.motion.tasks.task_oracle`)."""
    side = chair_yaw + math.radians(rng.uniform(-80.0, 80.0))
    start = stand_xy + rng.uniform(*RESUME_NEAR_CHAIR_M) * np.array([math.cos(side), math.sin(side)])
    toward = math.atan2(*(stand_xy - start)[::-1])
    heading = _wrap(toward + math.radians(rng.uniform(-RESUME_CHAIR_HEADING_DEG, RESUME_CHAIR_HEADING_DEG)))
    to_start = _into_start_frame(start, heading)
    b = MotionBuilder(gait=_gait(rng, p), rng=rng).idle(rng.uniform(0.3, 0.8))
    spot = to_start(stand_xy)
    if np.linalg.norm(spot) < 2 * b.gait.step_length:
        b.step_to(spot)
    else:
        b.walk_path(np.stack([np.zeros(2), spot]), face_path=True)
    return _sit_at(b, rng, seat, _wrap(chair_yaw - heading), to_start(seat_xy), spot,
                   progress_before=[heading, 0.0])


RESUMABLE = ("navigate_sit", "navigate_circle")
"""The tasks the synthesizer's ``resume`` starts part of the way through."""
RESUME_SWEPT_RANGE = (0.0, 0.95)
"""The share of the loop a resumed circle (``resume``) has already swept (drawn uniformly)."""
RESUME_RADIUS_RANGE = (-0.3, 0.4)
"""How far off the loop's radius a resumed circle starts, as a fraction of it (drawn uniformly)."""
RESUME_HEADING_DEG = 40.0
"""How far a resumed circle's start heading is off the loop's tangent (drawn uniformly either side)."""


@synthesizer("navigate_circle")
def _navigate_circle(rng, p):
    item, _d, _ = _polar(rng, (1.5, 3.5), 45.0)
    item = np.asarray(p.pop("item_position", item), dtype=float)
    radius = float(p.pop("radius", rng.uniform(0.6, 1.0)))
    direction = int(p.pop("direction", rng.choice([-1, 1])))
    start_angle = math.atan2(-item[1], -item[0])
    approach = item + radius * np.array([math.cos(start_angle), math.sin(start_angle)])
    if p.pop("resume", False):
        return _resumed_circle(rng, p, item, radius, direction, start_angle)
    b = MotionBuilder(gait=_gait(rng, p), rng=rng).idle(rng.uniform(0.3, 0.8))
    _walk_to(b, rng, p, approach)
    b.turn_in_place(_wrap(start_angle + direction * math.pi / 2 - b.center[2]))
    b.walk_path(_circle_path(rng, p, item, radius, start_angle, direction), face_path=False)
    return _face_the_circled(b, rng, item, radius, direction, approach)


def _face_the_circled(b: MotionBuilder, rng, item: np.ndarray, radius: float, direction: int,
                      loop_end: np.ndarray, **meta):
    """Face the circled ``item`` and idle (the end of nav & circle); ``(builder, metadata)``."""
    _face(b, item)
    b.idle(rng.uniform(0.4, 0.8))
    return b, {"item_position": item.tolist(), "radius": radius, "direction": direction,
               "target_position": loop_end.tolist(), **meta}


def _resumed_circle(rng, p, item: np.ndarray, radius: float, direction: int, start_angle: float):
    """The loop of the episode laid out by ``item``, ``radius``, ``direction`` and ``start_angle``, resumed from a
    standstill part of the way round (:data:`RESUME_SWEPT_RANGE`), off the loop's radius and tangent: the states a
    planner reaches when it stops or drifts mid-loop, with the rest of the loop to do. The motion starts at the
    origin facing +x as every motion does, so the layout is moved into that frame; ``progress_before`` holds the
    task's progress at the start (:func:`~physiflow.motion.tasks.task_oracle`: heading turned and angle swept, rad)."""
    swept = 2 * math.pi * rng.uniform(*RESUME_SWEPT_RANGE)
    angle = start_angle + direction * swept
    resume_radius = radius * (1.0 + rng.uniform(*RESUME_RADIUS_RANGE))
    start = item + resume_radius * np.array([math.cos(angle), math.sin(angle)])
    turned = _wrap(start_angle + direction * math.pi / 2) + direction * swept
    turned += math.radians(rng.uniform(-RESUME_HEADING_DEG, RESUME_HEADING_DEG))
    heading = _wrap(turned)
    item_here = _into_start_frame(start, heading)(item)
    b = MotionBuilder(gait=_gait(rng, p), rng=rng).idle(rng.uniform(0.3, 0.8))
    b.walk_path(_circle_path(rng, p, item_here, radius, start_angle - heading, direction, swept_before=swept,
                             resume_radius=resume_radius), face_path=True)
    loop_end = item_here + radius * np.array([math.cos(start_angle - heading), math.sin(start_angle - heading)])
    return _face_the_circled(b, rng, item_here, radius, direction, loop_end,
                             progress_before=[turned, direction * swept])


@synthesizer("stand_up")
def _stand_up(rng, p):
    seat = float(p.pop("seat_height", rng.uniform(*SEAT_HEIGHT_RANGE_M)))
    b = MotionBuilder(seated_height=seat, seated_back=SEAT_TRANSFER_BACK, gait=_gait(rng, p), rng=rng)
    b.idle(rng.uniform(0.5, 1.0))
    seat_xy = b.pelvis[:2].copy()
    b.stand_up(seconds=rng.uniform(1.6, 2.4)).idle(rng.uniform(0.5, 1.0))
    meta = {"seat_position": seat_xy.tolist(), "seat_height": seat, "chair_yaw": 0.0,
            "stand_height": b.stand_height}
    return b, meta


@synthesizer("locomotion")
def _locomotion(rng, p):
    distance = float(p.pop("distance", rng.uniform(*WALK_FORWARD_RANGE_M)))
    direction = float(p.pop("direction", math.radians(rng.uniform(-10, 10))))
    end = distance * np.array([math.cos(direction), math.sin(direction)])
    b = MotionBuilder(gait=_gait(rng, p), rng=rng).idle(rng.uniform(0.3, 0.8))
    b.walk_path(np.stack([np.zeros(2), end]), face_path=False).idle(rng.uniform(0.3, 0.6))
    meta = {"distance": distance, "direction": direction, "target_position": end.tolist(),
            "speed": b.gait.step_length / (b.gait.step_time + b.gait.double_support)}
    return b, meta


def _turn(rng, p, angle: float):
    angle = float(p.pop("turn_angle", angle))
    b = MotionBuilder(gait=_gait(rng, p), rng=rng).idle(rng.uniform(0.3, 0.8))
    b.turn_in_place(angle).idle(rng.uniform(0.4, 0.8))
    return b, {"turn_angle": angle}


@synthesizer("turn_around")
def _turn_around(rng, p):
    return _turn(rng, p, float(rng.choice([-1, 1])) * math.pi)


@synthesizer("turn_left")
def _turn_left(rng, p):
    return _turn(rng, p, math.radians(rng.uniform(*TURN_LEFT_RANGE_DEG)))


@synthesizer("raise_arm")
def _raise_arm(rng, p):
    side = str(p.pop("side", rng.choice(["left", "right"])))
    if side not in ("left", "right"):
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    outward = 1.0 if side == "left" else -1.0
    pose = {"shoulder_pitch": rng.uniform(-2.9, -2.6), "shoulder_roll": outward * rng.uniform(0.1, 0.3),
            "shoulder_yaw": 0.0, "elbow": rng.uniform(0.0, 0.3)}
    b = MotionBuilder(gait=_gait(rng, p), rng=rng).idle(rng.uniform(0.5, 1.0))
    b.move_arm(side, pose, seconds=rng.uniform(1.0, 1.6)).idle(rng.uniform(1.0, 2.0))
    return b, {"side": side}


class SynthesisError(RuntimeError):
    """A seed whose motion the synthesizer cannot build within tolerance (rare; the caller skips the seed)."""


@dataclass
class PlannedMotion:
    """A task motion before its leg IK (:func:`plan_motion`): the builder holding its per-frame targets, the
    instruction and the metadata (all of :class:`SynthesizedMotion`'s but ``duration``)."""

    builder: MotionBuilder
    instruction: str
    metadata: dict[str, Any] = field(default_factory=dict)


def plan_motion(task: str, *, seed: int, **params: Any) -> PlannedMotion:
    """Everything :func:`synthesize` draws for ``task`` and ``seed`` (same ``params``), without solving the
    leg IK: the scene's layout, the instruction and the pelvis path (:attr:`MotionBuilder.pelvis_path`) are
    known without it. Unknown parameters raise a ``ValueError``."""
    spec = task_spec(task)
    if task not in SYNTHESIZERS:
        raise ValueError(f"task {task!r} has no registered synthesizer (physiflow.motion.synth.synthesizer)")
    rng = np.random.default_rng([seed, spec.task_id])
    p = dict(params)
    words = {"color": str(p.pop("color", rng.choice(COLORS))), "item": str(p.pop("item", rng.choice(ITEMS)))}
    builder, meta = SYNTHESIZERS[task](rng, p)
    p.pop("path_wander_deg", None)  # a task without a walk to a goal has no path to wander
    check_circle_wobble(float(p.pop("circle_wobble", 0.0)))  # nor one without a circle a loop to wobble
    check_loop_overshoot(float(p.pop("loop_overshoot", 0.0)))  # or to go on past its start
    check_approach_miss(float(p.pop("approach_miss_m", 0.0)))  # nor one without an object to walk to a miss
    p.pop("resume", None)  # nor one without a phase to resume from (RESUMABLE) a resume
    if p:
        raise ValueError(f"unknown parameters for task {task!r}: {sorted(p)}")
    words["side"] = meta.get("side", "")
    meta.update(task=task, seed=seed, stand_height=builder.stand_height,
                color=words["color"], item="chair" if spec.seated else words["item"],
                pelvis_seat_offset=PELVIS_SEAT_OFFSET)
    return PlannedMotion(builder, instruction_for(task, rng, **words), meta)


def synthesize(task: str, *, seed: int, **params: Any) -> SynthesizedMotion:
    """Synthesize one motion of ``task`` (one of :data:`TASKS`) from ``seed``.

    ``params`` fix what would otherwise be randomised: gait fields of :class:`GaitParams`
    (``step_length``, ``pelvis_height``..., and ``turn_pause``, a training-data option: turns on the spot that stop
    part of the way round for up to that many seconds), and per task e.g. ``item_position``, ``stop_distance``,
    ``seat_height``, ``radius``, ``direction``, ``distance``, ``turn_angle``, ``side``, ``color``, ``item``;
    ``path_wander_deg`` (every task; default 0) lets the walks to a goal (the four navigation tasks) start along a
    heading drawn within that many degrees of straight ahead (a training-data option: mid-walk the goal is then
    not always ahead, so only the views can say where it is); ``circle_wobble`` (every task; default 0) lets the loop
    of ``navigate_circle`` swell and shrink by up to that fraction of its radius (a training-data option: the
    item is then not always square to the side while the loop goes on); ``loop_overshoot`` (every task; default 0)
    lets that loop go on that fraction of a turn past its start (a training-data option: a planner that stops its
    loop a little early still goes round); ``approach_miss_m`` (every task; default 0)
    ends the walks of ``navigate_sit`` and ``navigate_circle`` up to that far off the spot they walk to, and a
    shuffle corrects it (a training-data option: a planner that stops short has seen how to finish);
    ``resume`` (every task; default False) starts the tasks of :data:`RESUMABLE` from a standstill part of the way
    through: the loop of ``navigate_circle`` part of the way round, off its radius and tangent, and ``navigate_sit``
    near the chair, off its spot and heading; the task's progress so far is in ``metadata["progress_before"]`` (a
    training-data option: a planner that stops or drifts mid-task has seen how to go on).
    Unknown parameters raise a ``ValueError``.
    """
    planned = plan_motion(task, seed=seed, **params)
    clip, residual = planned.builder.build(name=f"{task}_{seed}")
    if residual > MAX_IK_RESIDUAL:
        raise SynthesisError(f"{task} seed {seed}: leg IK residual {residual:.2e} exceeds {MAX_IK_RESIDUAL}")
    meta = planned.metadata | {"duration": clip.duration}
    if task_spec(task).seated:
        clip = dataclasses.replace(clip, seat=Seat.of_metadata(meta))
    return SynthesizedMotion(clip, planned.instruction, meta)


__all__ = ["COLORS", "ITEMS", "RESUMABLE", "SYNTHESIZERS", "TASKS", "GaitParams", "MotionBuilder", "PlannedMotion",
           "SynthesisError", "SynthesizedMotion", "check_approach_miss", "check_circle_wobble", "check_loop_overshoot",
           "check_path_wander",
           "navigation_target", "plan_motion", "synthesize", "synthesizer"]
