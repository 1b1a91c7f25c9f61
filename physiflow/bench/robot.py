"""``robot`` benchmark: physics steps/s of physiflow's G1 against Unitree's reference MJCF.

Both models run in the same process with the same options (1 kHz timestep, implicitfast integrator,
default PD servos, a ground plane), one thread, so the difference is what primitive collision
geometry buys over Unitree's mesh collisions.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import mujoco
import numpy as np

from physiflow.bench import BenchResult, positive_float, positive_int, register
from physiflow.robot import add_ground_plane, attach_pd_servos, g1_spec, stand_qpos

DEFAULT_REFERENCE = Path("..") / "shared" / "reference" / "unitree_g1" / "g1_29dof.xml"


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--reference", type=Path, default=DEFAULT_REFERENCE,
                        help="Unitree's g1_29dof.xml (default: ../shared/reference/unitree_g1/g1_29dof.xml)")
    parser.add_argument("--seconds", type=positive_float, default=5.0, help="simulated seconds per timing repeat")
    parser.add_argument("--repeats", type=positive_int, default=3, help="timing repeats (best is reported)")


def pd_model(path: Path | None) -> mujoco.MjModel:
    """The G1 at ``path`` (None: built-in) with a floor, PD servos, 1 kHz implicitfast physics."""
    spec = g1_spec(path)
    add_ground_plane(spec)
    attach_pd_servos(spec)
    spec.option.timestep = 0.001
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    return spec.compile()


def _initial_state(model: mujoco.MjModel, scenario: str, stand: np.ndarray) -> mujoco.MjData:
    data = mujoco.MjData(model)
    data.qpos[:] = stand
    data.ctrl[:] = stand[7:]
    if scenario == "fallen":  # lying on its back: many more contacts than standing on two feet
        data.qpos[2] = 0.2
        data.qpos[3:7] = [np.cos(-np.pi / 4), 0.0, np.sin(-np.pi / 4), 0.0]
    mujoco.mj_forward(model, data)
    return data


def steps_per_second(model: mujoco.MjModel, scenario: str, stand: np.ndarray, *, seconds: float,
                     repeats: int) -> tuple[float, float]:
    """Best physics steps/s over ``repeats`` runs of ``seconds`` simulated, and the mean contact count."""
    nstep = round(seconds / model.opt.timestep)
    best, contacts = 0.0, 0.0
    for _ in range(repeats):
        data = _initial_state(model, scenario, stand)
        start = time.perf_counter()
        mujoco.mj_step(model, data, nstep=nstep)
        best = max(best, nstep / (time.perf_counter() - start))
        contacts = data.ncon
    return best, float(contacts)


@register("robot", _add_arguments)
def run(args: argparse.Namespace) -> BenchResult:
    """Physics steps/s of our G1 vs Unitree's reference MJCF (standing and fallen, PD at 1 kHz)."""
    models = {"physiflow": pd_model(None)}
    notes = []
    if args.reference.is_file():
        models["unitree_reference"] = pd_model(args.reference)
    else:
        notes.append(f"reference MJCF not found at {args.reference}: only physiflow's model was timed")
    stand = stand_qpos(models["physiflow"])
    rows, figures = [], {}
    for scenario in ("standing", "fallen"):
        for name, model in models.items():
            sps, ncon = steps_per_second(model, scenario, stand, seconds=args.seconds, repeats=args.repeats)
            rows.append({"model": name, "scenario": scenario, "steps_per_s": sps, "realtime_x": sps * 0.001,
                         "contacts_at_end": ncon})
            figures[f"{name}_{scenario}_steps_per_s"] = sps
        if "unitree_reference" in models:
            figures[f"speedup_{scenario}"] = (figures[f"physiflow_{scenario}_steps_per_s"]
                                              / figures[f"unitree_reference_{scenario}_steps_per_s"])
    return BenchResult(figures=figures, rows=rows, notes=notes)
