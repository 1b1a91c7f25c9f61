# %% [markdown]
# # Retrain a system's LeVERB-style baseline through its own tracker
#
# The baseline (`physiflow.modules.leverb.LatentVerbPolicy`: the intent's `z_vl` and the robot's state straight to
# joint actions, no planner) learns by DAgger from the tracker on the ground-truth motion, in the scenes
# (`physiflow.trainers.system.train_leverb`). A baseline trained through an older tracker is not compared on the
# same budget once the system's tracker changes: this retrains it on the system's current intent and tracker,
# keeps every other brain, and writes a new system folder with the DAgger history beside it.
#
#     python examples/retrain_leverb.py --out outputs/sys_leverb --iterations 8 --frames 1500
#     python -m physiflow.eval tasks --system outputs/sys_leverb/system --variants leverb --modes physics \
#         --episodes 10 --seed 0 --json PATH

# %%
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from physiflow.modules.system import PhysiFlowSystem
from physiflow.trainers.system import SystemTrainingConfig, train_leverb


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--system", type=Path, help="the system whose baseline is retrained (default: shipped)")
    parser.add_argument("--out", type=Path, required=True, help="where to write the new system folder")
    parser.add_argument("--iterations", type=int, default=SystemTrainingConfig.leverb_iterations,
                        help="DAgger iterations")
    parser.add_argument("--frames", type=int, default=SystemTrainingConfig.leverb_frames,
                        help="frames collected per DAgger iteration")
    parser.add_argument("--seed", type=int, default=SystemTrainingConfig.seed)
    args = parser.parse_args(argv)
    for name in ("iterations", "frames"):
        if getattr(args, name) <= 0:
            parser.error(f"--{name} must be > 0, got {getattr(args, name)}")
    system = PhysiFlowSystem.load(args.system)
    start = time.perf_counter()
    config = SystemTrainingConfig(leverb_iterations=args.iterations, leverb_frames=args.frames, seed=args.seed)
    system.leverb, history = train_leverb(system, config)
    system.save(args.out / "system")
    report = {"command": {k: str(v) for k, v in vars(args).items()}, "leverb_dagger": history,
              "seconds": round(time.perf_counter() - start, 1)}
    (args.out / "report.json").write_text(json.dumps(report, indent=2))
    print(f"retrained the baseline in {report['seconds']} s: {args.out / 'system'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
