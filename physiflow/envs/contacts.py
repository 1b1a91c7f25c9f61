"""Cheaper training physics: contact presets (which geoms collide) and solver presets (how hard the constraint
solver works), applied to a tracking scene's ``mujoco.MjSpec`` before it is compiled.

Contact presets:

* ``"full"`` — the model as built: every robot geom touches the floor and the chair, plus the robot's own
  self-collision pairs (feet, shins, thighs, hands against the body).
* ``"pairs"`` — explicit pairs only, as MuJoCo Playground's feet-only G1 does: feet–floor, the seat against the
  pelvis, hips and thighs, hand–thigh, and the rest of the chair against the limbs that meet it while seated (hands and
  shins against the seat, hands and torso against the back, feet and shins against the legs): a policy trained
  without them puts its hands through the chair, and the evaluation's chair then pushes it over as it rises.
  Nothing else collides (a fall ends the episode before it would).

Solver presets (``opt.iterations``, ``opt.ls_iterations``, ``opt.tolerance``):

* ``"exact"`` — the model's (100, 50, 1e-8): what the evaluation runs.
* ``"fast"`` — (4, 6, 1e-6): the few Newton iterations the peers train with (Playground 3 / 5, LocoMuJoCo 2 / 4).
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType

import mujoco

from physiflow.envs.scene_layout import SEAT_BODY

FLOOR = "floor"
_SEAT = f"{SEAT_BODY}_seat"
_CHAIR_LEGS = tuple(f"{SEAT_BODY}_leg{i}" for i in range(4))
_BOTH = ("left", "right")
CONTACT_PAIRS: tuple[tuple[str, str], ...] = (
    (FLOOR, "left_foot"), (FLOOR, "right_foot"),
    (_SEAT, "pelvis"), (_SEAT, "left_thigh"), (_SEAT, "right_thigh"),
    ("left_hand", "left_thigh"), ("left_hand", "right_thigh"), ("right_hand", "left_thigh"),
    ("right_hand", "right_thigh"),
    *((_SEAT, f"{side}_{part}") for side in _BOTH for part in ("hip_pitch", "hand", "shin")),
    *((f"{SEAT_BODY}_back", part) for part in ("left_hand", "right_hand", "torso")),
    *((leg, f"{side}_{part}") for leg in _CHAIR_LEGS for side in _BOTH for part in ("foot", "shin")),
)  # fmt: skip
"""The geom pairs that collide under the ``"pairs"`` preset (the floor or the chair's geom comes first)."""

CONTACT_PRESETS = ("full", "pairs")
SOLVER_PRESETS: Mapping[str, tuple[int, int, float]] = MappingProxyType(
    {"exact": (100, 50, 1e-8), "fast": (4, 6, 1e-6)})
"""Solver presets by name: ``(iterations, ls_iterations, tolerance)``."""


def check_physics_presets(*, contacts: str, solver: str) -> None:
    """A ``ValueError`` listing the known presets for an unknown contact or solver preset."""
    if contacts not in CONTACT_PRESETS:
        raise ValueError(f"unknown contact preset {contacts!r}; known: {list(CONTACT_PRESETS)}")
    if solver not in SOLVER_PRESETS:
        raise ValueError(f"unknown solver preset {solver!r}; known: {sorted(SOLVER_PRESETS)}")


def apply_physics_presets(spec: mujoco.MjSpec, *, contacts: str = "full", solver: str = "exact") -> None:
    """Set ``spec``'s collisions to the ``contacts`` preset and its solver to the ``solver`` preset (in place).
    The spec must hold the floor, the G1 and, for the seat pairs, the tracking scene's chair."""
    check_physics_presets(contacts=contacts, solver=solver)
    spec.option.iterations, spec.option.ls_iterations, spec.option.tolerance = SOLVER_PRESETS[solver]
    if contacts == "full":
        return
    for geom in spec.geoms:
        geom.contype = geom.conaffinity = 0
    for pair in list(spec.pairs):
        spec.delete(pair)
    names = {geom.name for geom in spec.geoms}
    for first, second in CONTACT_PAIRS:
        if first in names and second in names:
            condim = 3 if FLOOR in (first, second) or first.startswith(SEAT_BODY) else 1
            spec.add_pair(geomname1=first, geomname2=second, condim=condim)
