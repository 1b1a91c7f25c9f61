# %% [markdown]
# # The planner with a perfect intent: which brain limits navigation?
#
# Swaps the intent for an oracle to decompose the nine-task failures. The flow model (stage 3's recipe) is
# trained on synthesized task motions conditioned on :func:`physiflow.motion.tasks.task_oracle`: the task, its
# goal point in the robot's heading frame, the instruction's side and the chair's facing. Those are what a perfect
# intent would hold. On held-out motions the hierarchy then runs kinematically in closed loop (no scenes, no
# tracker), and the task predicates judge the executed trajectory, as `eval tasks --modes kinematic` does. Rows:
#
# * `oracle_feedback`: the features are read again before every chunk from where the robot is (a perfect intent);
# * `oracle_frozen`: the features of the first state, held for the whole episode (an intent that reads the goal
#   once and never sees the robot move);
# * `oracle_feedback_goal{E}m` (`--goal-error E ...`): read every chunk, but with each goal E metres off in a
#   direction drawn per episode: how well the intent has to place the goal;
# * `ground_truth`: the held-out motions themselves (the predicates' ceiling).
#
# `--stage4-steps N` then fine-tunes the flow (trained here or given by `--flow`) through the frozen tracker on its
# rollouts of the training motions (the paper's stage 4, on the oracle features) and judges the fine-tuned flow.
#
# Each oracle row comes per classifier-free guidance scale (`--guidance`, for a flow trained with
# `--latent-dropout`), with `z_sensitivity` (one chunk's error from true states with the features shuffled across
# samples, divided by the error with their own: 1 for a planner that ignores them). `--frame-stride 5` plans 1 s.
#
# If `oracle_feedback` succeeds where the shipped system fails, the planner is able and the latent's content (the
# intent) limits. Where it fails too, the planner limits, given even the exact goal.
#
#     python examples/planner_oracle.py --out outputs/planner_oracle --seeds 120 --steps 6000
#     python examples/planner_oracle.py --out outputs/planner_oracle_cfg --seeds 120 --steps 6000 \
#         --latent-dropout 0.2 --guidance 1 3

# %%
from __future__ import annotations

import argparse
import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import torch
from torchrl.record.loggers.csv import CSVLogger

from physiflow.checkpoints import SHIPPED_SYSTEM
from physiflow.data.motion_chunks import motion_chunk_dataset
from physiflow.envs.scene import SceneConfig
from physiflow.eval.planner import executed_clip, root_pauses, z_sensitivity
from physiflow.eval.tasks import wilson_interval
from physiflow.modules.flow import MotionFlowMatcher
from physiflow.modules.hierarchy import rollout_chunks
from physiflow.modules.tracker import MotionTracker
from physiflow.motion import TASKS, evaluate_task, synthesize
from physiflow.motion.synth import RESUMABLE, check_loop_overshoot
from physiflow.motion.tasks import PROGRESS_ORACLE_DIM, task_oracle
from physiflow.robot.conventions import quat_yaw, unpack_state
from physiflow.trainers.readout import oracle_flow_stage, oracle_stage4_samples, synthesized_task_motions
from physiflow.trainers.system import SystemTrainingConfig, train_stage4

HELD_OUT_SEED = 5_000  # above every synthesizer seed our training runs use
EXECUTE = 5


# %%
def oracle_of(motions, *, goal_error: float = 0.0, seed: int = 0, progress: bool = False):
    """``latent_of(state_world [B, 38], chunk) -> [B, D]`` for the episodes of ``motions``, each goal placed
    ``goal_error`` (m) off in a direction drawn per episode (an intent that mislocates it by that much); with
    ``progress`` the task's progress since chunk 0 follows, from the chunks' start states (as odometry has it)."""
    bearing = np.random.default_rng(seed).uniform(0.0, 2 * np.pi, len(motions))
    offsets = goal_error * np.stack([np.cos(bearing), np.sin(bearing)], axis=1)
    history = []  # (root positions [B, 3], headings [B]) at each chunk's start since chunk 0

    def latent_of(state: torch.Tensor, chunk: int) -> torch.Tensor:
        s = unpack_state(state.double())
        if chunk == 0:
            history.clear()
        history.append((s.root_pos.numpy(), quat_yaw(s.root_quat).numpy()))
        roots, headings = (np.stack(part, axis=1) for part in zip(*history, strict=True))
        rows = [task_oracle(m.metadata["task"], m.metadata, roots[i], headings[i], goal_offset=offsets[i],
                            progress=progress)[-1:]
                for i, m in enumerate(motions)]
        return torch.as_tensor(np.concatenate(rows), dtype=state.dtype)
    return latent_of


def frozen(latent_of, start: torch.Tensor):
    z = latent_of(start, 0)
    return lambda state, chunk: z


def judge(motions, states: torch.Tensor | None) -> list[dict]:
    """One record per motion: its task's predicate on the executed world states ``[B, T, 38]`` (``None``: on the
    motions themselves), and where the trajectory stands still (:func:`root_pauses`)."""
    records = []
    for i, motion in enumerate(motions):
        clip = motion.clip if states is None else executed_clip(states[i])
        result = evaluate_task(motion.metadata["task"], clip, motion.metadata)
        records.append({"task": motion.metadata["task"], "seed": motion.metadata["seed"],
                        "success": bool(result["success"]),
                        **{k: float(v) for k, v in result.items() if k != "success"}, **root_pauses(clip)})
    return records


def summarize(records: list[dict]) -> dict:
    per_task = {}
    for task in TASKS:
        rows = [r for r in records if r["task"] == task]
        wins = sum(r["success"] for r in rows)
        errors = {k: float(np.mean([r[k] for r in rows])) for k in rows[0] if k not in ("task", "seed", "success")}
        per_task[task] = {"success": wins / len(rows), "interval": wilson_interval(wins, len(rows)), **errors}
    return {"success": float(np.mean([t["success"] for t in per_task.values()])),
            "longest_pause_s": float(np.mean([r["longest_pause_s"] for r in records])), "per_task": per_task}


def evaluate(flow, held_out, *, seed: int, guidance: list[float], goal_errors: list[float]) -> dict:
    # each episode as long as a scene episode of its motion (the motion plus the scene's extra time)
    lengths = [SceneConfig().episode_steps(m.clip.num_frames) for m in held_out]
    chunks = math.ceil(max(lengths) / EXECUTE)
    start = torch.as_tensor(np.stack([m.clip.state[0] for m in held_out]), dtype=torch.float32)
    progress = flow.config.latent_dim == PROGRESS_ORACLE_DIM
    latent_of = oracle_of(held_out, progress=progress)
    chunk_data = motion_chunk_dataset(held_out, stride=10, oracle=True, progress=progress,
                                      frame_stride=flow.config.frame_stride)
    report = {"ground_truth": summarize(judge(held_out, None))}
    for w in guidance:
        flow.config = dataclasses.replace(flow.config, guidance_scale=w)
        previous = chunk_data["previous"] if flow.config.context_frames else None
        sensitivity = z_sensitivity(flow, chunk_data["state"], chunk_data["motion"], chunk_data["motion_mask"],
                                    chunk_data["z_vl"], previous=previous, seed=seed)
        rows = [("oracle_feedback", latent_of), ("oracle_frozen", frozen(latent_of, start))]
        rows += [(f"oracle_feedback_goal{e:g}m", oracle_of(held_out, goal_error=e, seed=seed, progress=progress))
                 for e in goal_errors if e > 0]
        for name, z in rows:
            torch.manual_seed(seed)
            with torch.no_grad():
                executed = rollout_chunks(flow, start, z, chunks=chunks, execute=EXECUTE,
                                          horizon=flow.config.chunk_frames)
            records = judge(held_out, [torch.cat([start[i : i + 1], executed[i, :n]]) for i, n in enumerate(lengths)])
            report[f"{name}_w{w:g}"] = {**summarize(records), "guidance": w, "z_sensitivity": sensitivity,
                                        "records": records}
    return report


def markdown(report: dict) -> str:
    names = list(report["rows"])
    lines = ["| task | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for task in TASKS:
        lines.append(f"| {task} | " + " | ".join(f"{report['rows'][n]['per_task'][task]['success']:.2f}"
                                                 for n in names) + " |")
    lines.append("| **mean** | " + " | ".join(f"**{report['rows'][n]['success']:.3f}**" for n in names) + " |")
    lines.append("| longest pause (s) | " + " | ".join(f"{report['rows'][n]['longest_pause_s']:.2f}" for n in names)
                 + " |")
    lines.append("| z_sensitivity | " + " | ".join(f"{report['rows'][n].get('z_sensitivity', float('nan')):.2f}"
                                                  for n in names) + " |")
    return "\n".join(lines) + "\n"


def fine_tune_in_physics(flow: MotionFlowMatcher, args) -> MotionFlowMatcher:
    """Stage 4 on the oracle features: ``flow`` fine-tuned (in place) through the frozen ``--tracker`` on its
    rollouts of ``--stage4-seeds`` training motions per task, saved as ``OUT/oracle_flow_stage4.safetensors``."""
    tracker = MotionTracker.load(args.tracker)
    motions = synthesized_task_motions(args.stage4_seeds, wander_deg=args.wander_deg)
    samples = oracle_stage4_samples(tracker, motions, progress=args.progress, skip_still_start=args.skip_still_start)
    config = SystemTrainingConfig(finetune_steps=args.stage4_steps, batch_size=args.batch_size, seed=args.seed,
                                  finetune_tracking_weight=args.stage4_tracking_weight)
    logger = CSVLogger(exp_name="oracle_flow_stage4", log_dir=str(args.out / "logs"))
    train_stage4(flow.train(), tracker, samples, config, logger)
    flow.save(args.out / "oracle_flow_stage4.safetensors")
    return flow


# %%
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("outputs/planner_oracle"))
    parser.add_argument("--seeds", type=int, default=80, help="training motions per task")
    parser.add_argument("--held-out", type=int, default=10, help="held-out motions per task")
    parser.add_argument("--steps", type=int, default=6000)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--wander-deg", type=float, default=40.0)
    parser.add_argument("--circle-wobble", type=float, default=0.0,
                        help="every other training loop swells and shrinks by up to this fraction of its radius")
    parser.add_argument("--approach-miss", type=float, default=0.0,
                        help="every other training walk to a chair or a circled item ends up to this far (m) off "
                             "its spot and shuffles onto it")
    parser.add_argument("--loop-overshoot", type=float, default=0.0,
                        help="every training loop around an item goes on this fraction of a turn past its start")
    parser.add_argument("--turn-pause", type=float, default=0.0,
                        help="every other training motion's turns on the spot stop part of the way round for up to "
                             "this many seconds (GaitParams.turn_pause)")
    parser.add_argument("--resumes", type=int, default=0,
                        help="this many more training motions of each --resume-tasks start from a standstill part "
                             "of the way through (the synthesizer's resume)")
    parser.add_argument("--resume-tasks", nargs="+", default=list(RESUMABLE), help="the tasks --resumes resumes")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--frame-stride", type=int, default=1, help="MotionGeneratorConfig.frame_stride")
    parser.add_argument("--latent-dropout", type=float, default=0.0, help="FlowMatchingLoss.latent_dropout")
    parser.add_argument("--latent-noise", type=float, default=0.0, help="FlowMatchingLoss.latent_noise (std)")
    parser.add_argument("--guidance", type=float, nargs="+", default=[1.0], help="guidance scales to evaluate")
    parser.add_argument("--progress", action="store_true",
                        help="condition on the task's progress too (task_oracle(progress=True): heading turned, "
                             "angle swept around a circled goal)")
    parser.add_argument("--context-frames", type=int, default=0, help="MotionGeneratorConfig.context_frames")
    parser.add_argument("--context-dropout", type=float, default=0.0,
                        help="FlowMatchingLoss.context_dropout: the share of training chunks whose motion context is "
                             "replaced by a robot at rest, so that the latent, not the velocity alone, decides")
    parser.add_argument("--latent-on-motion", action="store_true",
                        help="MotionGeneratorConfig.latent_on_motion: the latent added to every motion token too")
    parser.add_argument("--skip-still-start", action="store_true",
                        help="train without the motions' opening standstills (motion_chunk_dataset's "
                             "skip_still_start): a still robot sets off instead of waiting a random while")
    parser.add_argument("--flow", type=Path, help="evaluate this oracle flow instead of training one")
    parser.add_argument("--stage4-steps", type=int, default=0,
                        help="then fine-tune the flow this many steps through the frozen tracker (stage 4) on its "
                             "rollouts of --stage4-seeds training motions per task, and evaluate the result")
    parser.add_argument("--stage4-seeds", type=int, default=10, help="training motions per task stage 4 rolls out")
    parser.add_argument("--stage4-tracking-weight", type=float, default=SystemTrainingConfig.finetune_tracking_weight,
                        help="stage 4's weight on the tracker's action error (the flow-matching term has weight 1)")
    parser.add_argument("--tracker", type=Path, default=SHIPPED_SYSTEM / "tracker.safetensors",
                        help="stage 4's frozen tracker (default: the shipped system's)")
    parser.add_argument("--goal-error", type=float, nargs="*", default=[],
                        help="also run oracle_feedback with each goal this far off (m), in a direction per episode")
    args = parser.parse_args(argv)
    for name in ("seeds", "held_out", "steps", "batch_size", "stage4_seeds"):
        if getattr(args, name) <= 0:
            parser.error(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)}")
    for name in ("resumes", "stage4_steps", "turn_pause"):
        if getattr(args, name) < 0:
            parser.error(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    unknown = [t for t in args.resume_tasks if t not in RESUMABLE]
    if unknown:
        parser.error(f"--resume-tasks: {unknown} cannot be resumed; expected some of {list(RESUMABLE)}")
    try:
        check_loop_overshoot(args.loop_overshoot, name="--loop-overshoot")
    except ValueError as error:
        parser.error(str(error))
    if any(e < 0 for e in args.goal_error):
        parser.error(f"--goal-error must be >= 0, got {args.goal_error}")
    args.out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(args.seed)
    if args.flow is None:
        logger = CSVLogger(exp_name="oracle_flow", log_dir=str(args.out / "logs"))
        config = SystemTrainingConfig(flow_steps=args.steps, batch_size=args.batch_size,
                                      flow_frame_stride=args.frame_stride, flow_latent_dropout=args.latent_dropout,
                                      flow_context_frames=args.context_frames,
                                      flow_context_dropout=args.context_dropout,
                                      flow_latent_on_motion=args.latent_on_motion,
                                      flow_latent_noise=args.latent_noise,
                                      flow_skip_still_start=args.skip_still_start,
                                      finetune_steps=0)
        motions = synthesized_task_motions(args.seeds, wander_deg=args.wander_deg,
                                           circle_wobble=args.circle_wobble, approach_miss_m=args.approach_miss,
                                           loop_overshoot=args.loop_overshoot, turn_pause=args.turn_pause,
                                           resumes=args.resumes, resume_tasks=tuple(args.resume_tasks))
        flow, _ = oracle_flow_stage(motions, config, logger, progress=args.progress)
        flow.save(args.out / "oracle_flow.safetensors")
    else:
        flow = MotionFlowMatcher.load(args.flow)
    if args.stage4_steps:
        flow = fine_tune_in_physics(flow, args)
    held_out = [synthesize(task, seed=HELD_OUT_SEED + i) for task in TASKS for i in range(args.held_out)]
    report = {"command": vars(args) | {"out": str(args.out), "flow": str(args.flow), "tracker": str(args.tracker)},
              "rows": evaluate(flow.eval(), held_out, seed=args.seed, guidance=args.guidance,
                               goal_errors=args.goal_error)}
    (args.out / "planner_oracle.json").write_text(json.dumps(report, indent=2))
    (args.out / "planner_oracle.md").write_text(markdown(report))
    print(markdown(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
