# %% [markdown]
# # A system that plans on the task oracle's features, read out of its intent
#
# The decomposition (`examples/planner_oracle.py`) showed that a flow model conditioned on
# `physiflow.motion.tasks.task_oracle` (the task, its goal in the robot's heading frame, the instruction's side and
# the chair's facing) walks to goals and turns by the amount asked, where one conditioned on the 256-d `z_vl` does
# not. This script builds the system that uses it (see `physiflow.modules.readout`):
#
# 1. the intent (a system's, or `--intent`) runs on a VLA dataset's samples; a `TaskReadout` is fitted from its
#    outputs (`--inputs`: by default its fused feature, ego keypoints and odometry; `z_vl` for its prior mean) to
#    the oracle features of each sample (`--goal-frame start`: of its episode's start; `fit_task_readout`,
#    held-out episodes reported per task);
# 2. the flow model is stage 3's recipe on the oracle features of synthesized motions (`--flow`: one trained by
#    `examples/planner_oracle.py`; otherwise trained here, `oracle_flow_stage`);
# 3. intent + readout + flow + the tracker are saved as a system folder, for
#    `python -m physiflow.eval tasks --system OUT/system`, with a LeVERB-style baseline on its intent's `z_vl`:
#    trained here by DAgger through its tracker with `--leverb-iterations N`; otherwise the base's, when its intent
#    is kept.
#
#     python examples/train_readout_system.py --dataset outputs/vla_readout --out outputs/readout_system \
#         --flow outputs/planner_oracle/oracle_flow.safetensors

# %%
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")  # headless views for the baseline's DAgger, set before mujoco loads

import torch
from torchrl.record.loggers.csv import CSVLogger

from physiflow.data.vla_dataset import VLADataset
from physiflow.modules.flow import MotionFlowMatcher
from physiflow.modules.hierarchy import HierarchyConfig
from physiflow.modules.intent import INTENT_OUTPUTS, IntentCVAE
from physiflow.modules.readout import GOAL_FRAMES, TaskReadoutConfig
from physiflow.modules.system import BRAIN_FILES, PhysiFlowSystem
from physiflow.modules.tracker import MotionTracker
from physiflow.motion import TASKS
from physiflow.trainers.intent import prepare_samples
from physiflow.trainers.readout import (
    closed_loop_readout_samples,
    evaluate_readout,
    fit_task_readout,
    intent_outputs,
    oracle_flow_stage,
    readout_targets,
    synthesized_task_motions,
)
from physiflow.trainers.system import SystemTrainingConfig, train_leverb

DAGGER_TASKS = ("navigation_long", "navigation_short", "navigate_sit", "navigate_circle")  # walks to a seen goal
DAGGER_SEED = 10_000  # scene seeds of the DAgger rounds, far from the evaluation's


# %%
def dataset_readout_samples(intent: IntentCVAE, dataset: VLADataset, tokenizer, *, inputs: tuple[str, ...],
                            goal_frame: str) -> dict[str, torch.Tensor]:
    """What ``intent`` computes (``inputs``) on ``dataset``'s samples (``z``), their targets in ``goal_frame``
    (``oracle``, :func:`readout_targets`) and episodes."""
    if dataset.scene_views != intent.scene_views:
        raise ValueError(f"the dataset's views {dataset.scene_views} are not the intent's {intent.scene_views}")
    samples = prepare_samples(dataset, tokenizer)
    return {"z": intent_outputs(intent, samples, inputs), "episode": samples["episode"],
            "oracle": readout_targets(dataset.oracle(), dataset.oracle(at_start=True), goal_frame)}


def fit(data: dict[str, torch.Tensor], args, logger, config: TaskReadoutConfig | None = None):
    config = config or TaskReadoutConfig(intent_dim=data["z"].shape[1], inputs=tuple(args.inputs),
                                         goal_frame=args.goal_frame)
    torch.manual_seed(0)
    return fit_task_readout(data["z"], data["oracle"], data["episode"], steps=args.readout_steps, config=config,
                            logger=logger)


def readout_dagger(system: PhysiFlowSystem, data: dict[str, torch.Tensor], args, logger) -> list[dict]:
    """``args.readout_dagger`` rounds: the system drives new scenes, its readout is judged on what it met there and
    refitted on everything met so far (in place); one record per round."""
    history = []
    for round_ in range(args.readout_dagger):
        met = closed_loop_readout_samples(system, tasks=tuple(args.dagger_tasks), episodes=args.dagger_episodes,
                                          seed=DAGGER_SEED + 1000 * round_)
        figures = evaluate_readout(system.readout, met["z"], met["oracle"])
        met["episode"] = met["episode"] + int(data["episode"].max()) + 1
        data = {k: torch.cat([data[k], met[k]]) for k in data}
        system.readout, fit_report = fit(data, args, logger)
        history.append({"round": round_, "samples_met": len(met["z"]), "closed_loop": figures, "refit": fit_report})
        print(json.dumps({"round": round_, "closed_loop_goal_error_m": figures["goal_error_m"]}), flush=True)
    return history


def add_no_curriculum(base: PhysiFlowSystem, args, logger) -> dict:
    """Save ``base`` with ``args.no_curriculum_intent`` (an intent trained without the curriculum) as its
    ``no_curriculum`` variant: a readout of the base readout's settings fitted on that intent's outputs, planning
    with the base's flow model (a readout system's flow reads the task's features, not the intent); the report."""
    if base.readout is None or base.flow is None:
        raise SystemExit("--no-curriculum-intent: the base system needs a readout and a flow model")
    intent, config = IntentCVAE.load(args.no_curriculum_intent), base.readout.config
    data = dataset_readout_samples(intent, VLADataset(args.dataset), base.tokenizer, inputs=config.inputs,
                                   goal_frame=config.goal_frame)
    fitted, report = fit(data, args, logger, config=dataclasses.replace(config, progress=False))
    readout = fitted.with_progress(config.progress)
    brains = {name: getattr(base, name) for name in BRAIN_FILES}
    system = PhysiFlowSystem(**{**brains, "intent_no_curriculum": intent, "readout_no_curriculum": readout,
                                "flow_no_curriculum": base.flow}, hierarchy=base.hierarchy, siglip=base.siglip)
    system.save(args.out / "system")
    return {"command": {k: str(v) for k, v in vars(args).items()}, "readout_config": dataclasses.asdict(config),
            "readout_no_curriculum": report}


def planner(args, logger) -> MotionFlowMatcher:
    if args.flow is not None:
        return MotionFlowMatcher.load(args.flow)
    config = SystemTrainingConfig(flow_steps=args.flow_steps, batch_size=64, finetune_steps=0)
    flow, _ = oracle_flow_stage(synthesized_task_motions(args.seeds), config, logger)
    return flow.eval()


# %%
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--dataset", type=Path, required=True, help="a VLA dataset in the intent's views")
    parser.add_argument("--out", type=Path, default=Path("outputs/readout_system"))
    parser.add_argument("--base", type=Path, help="the system whose intent and tracker are used (default: shipped)")
    parser.add_argument("--intent", type=Path, help="this intent instead of the base system's")
    parser.add_argument("--tracker", type=Path, help="this tracker instead of the base system's")
    parser.add_argument("--flow", type=Path, help="an oracle flow model (examples/planner_oracle.py)")
    parser.add_argument("--seeds", type=int, default=120, help="synthesized motions per task (no --flow)")
    parser.add_argument("--flow-steps", type=int, default=6000)
    parser.add_argument("--readout-steps", type=int, default=3000)
    parser.add_argument("--inputs", nargs="+", default=list(TaskReadoutConfig.inputs), choices=INTENT_OUTPUTS,
                        help="what the readout reads of the intent (TaskReadoutConfig.inputs)")
    parser.add_argument("--leverb-iterations", type=int, default=0,
                        help="DAgger iterations of the LeVERB-style baseline on this system (0: the base's, if kept)")
    parser.add_argument("--leverb-frames", type=int, default=SystemTrainingConfig.leverb_frames,
                        help="frames collected per DAgger iteration")
    parser.add_argument("--readout-dagger", type=int, default=0,
                        help="DAgger rounds of the readout: the system drives new scenes, the readout is refitted")
    parser.add_argument("--dagger-episodes", type=int, default=8, help="scenes per task and DAgger round")
    parser.add_argument("--dagger-tasks", nargs="+", default=list(DAGGER_TASKS), choices=TASKS)
    parser.add_argument("--goal-frame", default=TaskReadoutConfig.goal_frame, choices=GOAL_FRAMES,
                        help="where the readout estimates the goal (TaskReadoutConfig.goal_frame)")
    parser.add_argument("--no-curriculum-intent", type=Path,
                        help="keep the base system and add this intent (trained with the curriculum off) as its "
                             "no_curriculum variant, with a readout of the base's settings fitted on it")
    args = parser.parse_args(argv)
    base = PhysiFlowSystem.load(args.base)
    if args.no_curriculum_intent is not None:
        start = time.perf_counter()
        report = add_no_curriculum(base, args, CSVLogger(exp_name="readout_no_curriculum",
                                                         log_dir=str(args.out / "logs")))
        report["seconds"] = time.perf_counter() - start
        (args.out / "report.json").write_text(json.dumps(report, indent=2))
        return 0
    intent = IntentCVAE.load(args.intent) if args.intent else base.intent
    tracker = MotionTracker.load(args.tracker) if args.tracker else base.tracker
    logger = CSVLogger(exp_name="readout_system", log_dir=str(args.out / "logs"))
    start = time.perf_counter()
    data = dataset_readout_samples(intent, VLADataset(args.dataset), base.tokenizer, inputs=tuple(args.inputs),
                                   goal_frame=args.goal_frame)
    readout, report = fit(data, args, logger)
    print(json.dumps(report))
    flow = planner(args, logger)
    hierarchy = HierarchyConfig(latent_dim=readout.out_dim, horizon=flow.config.chunk_frames,
                                condition_on=base.hierarchy.condition_on)
    leverb = base.leverb if args.intent is None else None  # the base's baseline reads the base's intent
    system = PhysiFlowSystem(intent=intent, tracker=tracker, flow=flow, readout=readout, leverb=leverb,
                             hierarchy=hierarchy, siglip=base.siglip)
    report = {"command": {k: str(v) for k, v in vars(args).items()}, "readout": report,
              "readout_dagger": readout_dagger(system, data, args, logger)}
    if args.leverb_iterations > 0:
        config = SystemTrainingConfig(leverb_iterations=args.leverb_iterations, leverb_frames=args.leverb_frames)
        system.leverb, report["leverb_dagger"] = train_leverb(system, config)
    system.save(args.out / "system")
    report["seconds"] = time.perf_counter() - start
    (args.out / "report.json").write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
