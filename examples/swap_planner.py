# %% [markdown]
# # Put another flow model into a trained system
#
# Swaps one brain: the planner of a system with a readout (`PhysiFlowSystem`, `physiflow.modules.readout`) for a
# flow model trained on the task oracle's features (`examples/planner_oracle.py`), keeping every other brain. A
# flow trained with `--progress` reads the task's progress as well: the readout is then given it
# (`TaskReadoutConfig.progress`, no new weights), and the hierarchy keeps the readout's memory
# (`TaskReadout.memory_width`). The result is a system folder that `python -m physiflow.eval tasks --system OUT`
# evaluates.
#
#     python examples/swap_planner.py --flow outputs/oracle_progress/oracle_flow.safetensors --out outputs/sys_progress
#
# `--odometry anchor` makes the intent read the progress of the planning anchor (the motion the planner plans, which
# the tracker follows with a lag) in place of the measured robot's (`HierarchyConfig.odometry`). `--pointer-memory
# on` makes a system with a goal pointer keep where it last saw the object, carried by the odometry, and take no more
# sightings once that place is nearer than `physiflow.modules.readout.POINTER_NEAR_M` (`carry_pointed`).
# `--sighting-odometry robot` places what the views see (the pointer's sightings, the readout's current-frame
# estimates) by the measured robot's odometry, whose camera saw them, where the intent reads the anchor's
# (`HierarchyConfig.sighting_odometry`, `physiflow.modules.readout.reframe`).

# %%
from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from physiflow.modules.flow import MotionFlowMatcher
from physiflow.modules.hierarchy import ODOMETRY_SOURCES
from physiflow.modules.system import PhysiFlowSystem
from physiflow.motion.tasks import ORACLE_DIM, PROGRESS_ORACLE_DIM


def with_planner(system: PhysiFlowSystem, flow: MotionFlowMatcher, *, odometry: str | None = None,
                 pointer_memory: bool | None = None, sighting_odometry: str | None = None) -> PhysiFlowSystem:
    """``system`` planning with ``flow`` (its readout given the task's progress where ``flow`` reads it); with
    ``odometry`` (``HierarchyConfig.odometry``) the intent reads that source's progress; ``pointer_memory``
    (default: as ``system``) keeps the pointer's last sighting (:func:`~physiflow.modules.readout.carry_pointed`);
    ``sighting_odometry="robot"`` (``HierarchyConfig.sighting_odometry``; default: as ``system``) places what the
    views see by the measured robot's odometry."""
    if system.readout is None:
        raise ValueError("the system has no readout: its planner reads z_vl, not the oracle's features")
    widths = {ORACLE_DIM: False, PROGRESS_ORACLE_DIM: True}
    if flow.config.latent_dim not in widths:
        raise ValueError(f"flow reads a latent of {flow.config.latent_dim}; an oracle flow reads {sorted(widths)}")
    readout = system.readout.with_progress(widths[flow.config.latent_dim])
    remember = system.hierarchy.memory_dim == system.readout.memory_width(remember=True) > 0
    if pointer_memory is not None:
        if pointer_memory and system.pointer is None:
            raise ValueError("pointer_memory keeps where the goal pointer saw the object: the system has no pointer")
        remember = pointer_memory
    hierarchy = dataclasses.replace(system.hierarchy, latent_dim=readout.out_dim, horizon=flow.config.chunk_frames,
                                    memory_dim=readout.memory_width(remember=remember),
                                    odometry=odometry or system.hierarchy.odometry,
                                    sighting_odometry=sighting_odometry or system.hierarchy.sighting_odometry)
    return PhysiFlowSystem(intent=system.intent, tracker=system.tracker, flow=flow, leverb=system.leverb,
                           readout=readout, pointer=system.pointer, hierarchy=hierarchy, siglip=system.siglip)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--system", type=Path, help="the system to change (default: the shipped one)")
    parser.add_argument("--flow", type=Path, required=True, help="the flow model's safetensors")
    parser.add_argument("--out", type=Path, required=True, help="where to write the new system folder")
    parser.add_argument("--odometry", choices=ODOMETRY_SOURCES, default=None,
                        help="whose progress the intent reads (HierarchyConfig.odometry; default: the system's)")
    parser.add_argument("--pointer-memory", choices=("on", "off"), default=None,
                        help="keep where the goal pointer last saw the object (default: as the system does)")
    parser.add_argument("--sighting-odometry", choices=("robot",), default=None,
                        help="place what the views see by the measured robot's odometry, where the intent reads the "
                             "anchor's (HierarchyConfig.sighting_odometry; default: as the system does)")
    args = parser.parse_args(argv)
    memory = None if args.pointer_memory is None else args.pointer_memory == "on"
    system = with_planner(PhysiFlowSystem.load(args.system), MotionFlowMatcher.load(args.flow),
                          odometry=args.odometry, pointer_memory=memory, sighting_odometry=args.sighting_odometry)
    print(f"wrote {system.save(args.out)} (latent {system.hierarchy.latent_dim}, memory "
          f"{system.hierarchy.memory_dim}, odometry {system.hierarchy.odometry})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
