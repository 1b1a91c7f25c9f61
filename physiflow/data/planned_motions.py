"""The motion a system's planner executes, as clips a tracker can train on.

The tracker meets the flow model's plans in the system, not the synthesized ground truth it is usually trained on:
chunks replanned every 0.1 s, blended, slowing where the planner hesitates. :func:`planned_motions` runs the
nine-task scenes in kinematic mode (the planner's chunks played back exactly, no physics) and turns each episode's
executed trajectory into a :class:`~physiflow.motion.clip.MotionClip` at the control rate, with the scene's chair
as its :class:`~physiflow.motion.clip.Seat`. :func:`write_planned_motions` / :func:`read_planned_motions` keep a set
in one safetensors file, written atomically.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import save_file
from tqdm import tqdm

from physiflow.motion.clip import MotionClip, Seat
from physiflow.motion.tasks import TASKS, check_task

PLANNED_PREFIX = "planned_"
"""The start of a planned clip's name (``planned_<task>_<seed>``); :func:`is_planned` reads it."""


def is_planned(name: str) -> bool:
    """Whether a clip name is one of :func:`planned_motions`' (mirrored or not)."""
    return name.startswith(PLANNED_PREFIX)


def planned_motions(system, *, episodes: int, seed: int = 0, tasks: Sequence[str] = TASKS,
                    variant: str = "physiflow") -> list[MotionClip]:
    """``episodes`` kinematic scene episodes per task of ``system``'s ``variant`` (env seeds ``seed + i``, as
    :func:`~physiflow.eval.tasks.run_episodes`), each episode's executed trajectory as a clip named
    ``planned_<task>_<env seed>`` at the control rate, with the scene's seat (``None`` without a chair)."""
    from physiflow.eval.tasks import run_episodes
    from physiflow.modules.system import KNOWN_VARIANTS

    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if variant not in KNOWN_VARIANTS or variant in ("ground_truth_motion", "leverb"):
        raise ValueError(f"variant must be a planning variant of {list(KNOWN_VARIANTS)} (not the ground truth or "
                         f"LeVERB, which plan no motion), got {variant!r}")
    for task in tasks:
        check_task(task)
    clips = []
    for task in tqdm(tasks, desc=f"planned motions ({variant}, kinematic)", unit="task"):
        for record in run_episodes(system, variant, "kinematic", task, episodes=episodes, seed=seed,
                                   trajectories=True):
            qpos, name = record["trajectory"], f"{PLANNED_PREFIX}{task}_{record['seed']}"
            clips.append(MotionClip(record["trajectory_fps"], qpos[:, :3], qpos[:, 3:7], qpos[:, 7:], name=name,
                                    source=f"{variant} plans", seat=record["seat"]))
    return clips


def write_planned_motions(clips: Sequence[MotionClip], path: str | Path, *, about: dict | None = None) -> Path:
    """``clips`` in one safetensors file at ``path`` (``qpos [T, 36]`` per clip, float32; the fps, names, seats and
    ``about`` in its metadata), written to a temporary name and moved into place when complete."""
    path = Path(path)
    if not clips:
        raise ValueError("write_planned_motions needs at least one clip")
    names = [c.name for c in clips]
    if len(set(names)) != len(names):
        raise ValueError(f"clip names must be unique to be stored, got repeats in {names}")
    tensors = {c.name: torch.from_numpy(np.ascontiguousarray(c.qpos, dtype=np.float32)) for c in clips}
    meta = {"fps": json.dumps([c.fps for c in clips]), "names": json.dumps(names),
            "seats": json.dumps([None if c.seat is None else dataclasses.asdict(c.seat) for c in clips]),
            "about": json.dumps(about or {})}
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    save_file(tensors, str(partial), metadata=meta)
    os.replace(partial, path)
    return path


def planned_motions_about(path: str | Path) -> dict:
    """The ``about`` a planned-motions file was written with."""
    with safe_open(str(_existing(path)), framework="pt") as f:
        return json.loads((f.metadata() or {}).get("about", "{}"))


def _existing(path: str | Path) -> Path:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no planned motions there (write them with write_planned_motions)")
    return path


def read_planned_motions(path: str | Path) -> list[MotionClip]:
    """The clips :func:`write_planned_motions` stored at ``path``."""
    path = _existing(path)
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata() or {}
        if "names" not in meta:
            raise ValueError(f"{path}: not a planned-motions file (its metadata has no 'names')")
        names, fps, seats = (json.loads(meta[k]) for k in ("names", "fps", "seats"))
        clips = []
        for name, rate, seat in zip(names, fps, seats, strict=True):
            qpos = f.get_tensor(name).numpy().astype(np.float64)
            clips.append(MotionClip(rate, qpos[:, :3], qpos[:, 3:7], qpos[:, 7:], name=name, source=str(path),
                                    seat=None if seat is None else Seat(**seat)))
    return clips
