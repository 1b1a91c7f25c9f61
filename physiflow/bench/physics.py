"""``physics`` benchmark: bare physics steps/s of the tracking scene under each contact and solver preset.

Each setting replays the same motion: the G1 starts on a synthesized task motion's first frame and its PD
servos hold the motion's joints frame by frame (no policy), at the training timestep, one thread; the robot
is put back on the motion's start when it falls. Only ``mj_step`` is timed.
"""

from __future__ import annotations

import argparse
import itertools
import time

import mujoco
import numpy as np

from physiflow.bench import BenchResult, positive_float, positive_int, register
from physiflow.envs.contacts import CONTACT_PRESETS, SOLVER_PRESETS


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--steps", type=positive_int, default=4000, help="physics steps timed per setting")
    parser.add_argument("--timestep", type=positive_float, default=0.005, help="physics timestep (s)")
    parser.add_argument("--task", default="navigate_sit", help="the synthesized task motion replayed")
    parser.add_argument("--pd-gains", default="stiff", help="PD servo scheme (physiflow.robot.SERVO_SCHEMES)")
    parser.add_argument("--repeats", type=positive_int, default=5,
                        help="rounds over all settings, interleaved (the best round of each is reported)")


def _model(contacts: str, solver: str, timestep: float, pd_gains: str) -> mujoco.MjModel:
    from physiflow.envs.suite import tracking_spec
    from physiflow.envs.tracking import TrackingConfig

    config = TrackingConfig(contacts=contacts, solver=solver, timestep=timestep, control_dt=timestep * 4,
                            pd_gains=pd_gains)
    return tracking_spec(config).compile()


def steps_per_s(model: mujoco.MjModel, qpos: np.ndarray, steps: int) -> float:
    """Bare ``mj_step`` rate holding the joints of ``qpos [T, 36]`` (one frame per 4 steps), from its start."""
    data = mujoco.MjData(model)
    qpos_start = qpos[0]
    data.qpos[:] = qpos_start
    mujoco.mj_forward(model, data)
    elapsed = 0.0
    for i in range(steps):
        data.ctrl[:] = qpos[min(i // 4, len(qpos) - 1), 7:]
        start = time.perf_counter()
        mujoco.mj_step(model, data)
        elapsed += time.perf_counter() - start
        if data.qpos[2] < 0.3 or i % (4 * len(qpos)) == 4 * len(qpos) - 1:  # fell, or the motion is over
            mujoco.mj_resetData(model, data)
            data.qpos[:] = qpos_start
            mujoco.mj_forward(model, data)
    return steps / elapsed


@register("physics", _add_arguments)
def run(args: argparse.Namespace) -> BenchResult:
    """Bare steps/s per (contact preset, solver preset), and each setting's speed-up over the full model."""
    from physiflow.motion import synthesize

    motion = synthesize(args.task, seed=0).clip.resample(1.0 / (4 * args.timestep))
    settings = list(itertools.product(CONTACT_PRESETS, SOLVER_PRESETS))
    models = {s: _model(*s, args.timestep, args.pd_gains) for s in settings}
    best = dict.fromkeys(settings, 0.0)
    for _ in range(args.repeats):  # interleaved, so that a machine's drift in speed touches every setting alike
        for setting in settings:
            best[setting] = max(best[setting], steps_per_s(models[setting], motion.qpos, args.steps))
    figures, rows = {}, []
    for (contacts, solver), rate in best.items():
        name = contacts + ("" if solver == "exact" else f"_{solver}_solver")
        figures[f"steps_per_s_{name}"] = rate
        rows.append({"contacts": contacts, "solver": solver, "iterations": SOLVER_PRESETS[solver][0],
                     "ls_iterations": SOLVER_PRESETS[solver][1], "tolerance": SOLVER_PRESETS[solver][2],
                     "steps_per_s": rate})
    for row in rows:
        row["speedup"] = row["steps_per_s"] / figures["steps_per_s_full"]
    figures["speedup_pairs_fast_solver"] = figures["steps_per_s_pairs_fast_solver"] / figures["steps_per_s_full"]
    notes = [f"best of {args.repeats} interleaved rounds of {args.steps} physics steps per setting at "
             f"{args.timestep * 1e3:g} ms, one thread, PD holding the "
             f"{args.task!r} motion (seed 0) from its start ({args.pd_gains} gains); reset on a fall"]
    return BenchResult(figures=figures, rows=rows, notes=notes)
