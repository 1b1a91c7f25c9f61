# %% [markdown]
# # A goal pointer: the named object's place from the ego view and the robot's pose
#
# The walks to an object need their goal within about 0.2 m; the readout of the intent's features places it
# 0.3-0.6 m off on new scenes, and farther once the robot leaves the paths its views were taken on. This script
# (see `physiflow.modules.pointer`):
#
# 1. draws pointer views (`physiflow.data.pointer_views`): many scenes, the robot placed on and off the task paths,
#    each view with the named object's image position and whether it is in view (skipped where `--views` exists);
# 2. trains a `GoalPointer` on them and judges it on held-out scenes (`--val-views`, another seed): the error in
#    the image and in the room (m) of `GoalPointer.locate`, by task and by range;
# 3. with `--system`, saves that system with the pointer added to `OUT/system`, for
#    `python -m physiflow.eval tasks --system OUT/system`.
#
#     python examples/train_goal_pointer.py --views outputs/pointer_views --val-views outputs/pointer_views_val \
#         --out outputs/goal_pointer --system physiflow/checkpoints/system

# %%
from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import asdict
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering of the views, set before mujoco loads

from torchrl.record.loggers.csv import CSVLogger

from physiflow.data.pointer_views import PointerViews, PointerViewsConfig, generate_pointer_views
from physiflow.modules.pointer import GoalPointerConfig
from physiflow.modules.system import PhysiFlowSystem
from physiflow.trainers.pointer import PointerTrainingConfig, evaluate_goal_pointer, train_goal_pointer

VALIDATION_SEED = 1  # the held-out views' scene seed (the training views use --seed)


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--views", type=Path, required=True, help="training views (drawn here when absent)")
    parser.add_argument("--val-views", type=Path, required=True, help="held-out views (drawn here when absent)")
    parser.add_argument("--scenes", type=int, default=3000, help="scenes of the training views, when drawn")
    parser.add_argument("--val-scenes", type=int, default=300, help="scenes of the held-out views, when drawn")
    parser.add_argument("--seed", type=int, default=0, help="the training views' scene seed")
    parser.add_argument("--steps", type=int, default=PointerTrainingConfig.steps)
    parser.add_argument("--batch-size", type=int, default=PointerTrainingConfig.batch_size)
    parser.add_argument("--channels", type=int, default=GoalPointerConfig.channels)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--system", type=Path, default=None, help="a system folder with a readout to add it to")
    parser.add_argument("--device", default="cpu")
    return parser.parse_args(argv)


def views_at(root: Path, scenes: int, seed: int) -> PointerViews:
    if not root.exists():
        generate_pointer_views(root, PointerViewsConfig(scenes=scenes, seed=seed))
    return PointerViews(root)


def main(argv=None) -> dict:
    args = parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    views = views_at(args.views, args.scenes, args.seed)
    held_out = views_at(args.val_views, args.val_scenes, VALIDATION_SEED)
    if held_out.config.seed == views.config.seed:
        raise ValueError(f"--val-views was drawn with the training views' seed ({views.config.seed}): not held out")
    config = PointerTrainingConfig(steps=args.steps, batch_size=args.batch_size)
    start = time.time()
    pointer = train_goal_pointer(views, config=config, pointer_config=GoalPointerConfig(channels=args.channels),
                                 device=args.device, logger=CSVLogger("pointer", log_dir=str(args.out / "logs")))
    minutes = (time.time() - start) / 60
    pointer.save(args.out / "goal_pointer.safetensors")
    report = {"training": asdict(config), "pointer": asdict(pointer.config), "train_views": len(views),
              "train_scenes": views.config.scenes, "minutes": round(minutes, 2),
              "held_out": evaluate_goal_pointer(pointer.cpu(), held_out)}
    if args.system is not None:
        base = PhysiFlowSystem.load(args.system)
        system = PhysiFlowSystem(intent=base.intent, tracker=base.tracker, flow=base.flow,
                                 flow_no_stage4=base.flow_no_stage4, leverb=base.leverb, readout=base.readout,
                                 pointer=pointer, hierarchy=base.hierarchy, siglip=base.siglip)
        report["system"] = str(system.save(args.out / "system"))
    (args.out / "pointer_report.json").write_text(json.dumps(report, indent=1))
    print(json.dumps({k: report["held_out"][k] for k in ("image_error", "place_error_m", "visibility_accuracy")},
                     indent=1))
    return report


if __name__ == "__main__":
    main()
