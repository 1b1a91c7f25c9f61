# %% [markdown]
# # Stage 1: train the G1 motion tracker (teacher, student, task fine-tuning)
#
# As in the paper: pre-train on general motion — the real retargeted clips of `g1_moves` (when
# `../shared` is present) plus synthesized task motions — first a privileged teacher with PPO, then the
# deployable student with PPO + behaviour cloning toward the teacher (DAgger on the student's own
# rollouts); finally fine-tune the student on task-specific synthesized motions of the nine tasks.
# Each phase logs CSV under `OUT/logs`, checkpoints under `OUT/checkpoints` and resumes with `--resume`.
#
# CPU default (this script's defaults): 64 envs x 16 steps per iteration, 200 Hz physics in training,
# wall-clock budgets per phase. GPU-scale configuration (BeyondMimic's scale, 4096 x 24 frames per iteration),
# on MuJoCo Warp with `pip install 'physiflow[warp]'`:
#
#     python examples/train_tracker.py --backend warp --device cuda --envs 4096 --steps 24 --collector sync \
#         --minutes 180 --out outputs/tracker_gpu
#
# Expected memory at that scale: MuJoCo Warp's model and data take about 0.11 MB per world (1.7 MB at 16
# worlds, 6.9 MB at 64, measured on CPU), so about 0.45 GB at 4096; one batch of 4096 x 24 frames (student,
# teacher and next observations, float32) about 1 GB. The time per iteration is still to be measured on a GPU.
#
#     python examples/train_tracker.py --out outputs/tracker --teacher-minutes 40 --student-minutes 15 \
#         --finetune-minutes 10 --ship

# %%
from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
from pathlib import Path

from physiflow.checkpoints import SHIPPED_STUDENT, SHIPPED_SYSTEM
from physiflow.data.planned_motions import (
    PLANNED_PREFIX,
    is_planned,
    planned_motions,
    planned_motions_about,
    read_planned_motions,
    write_planned_motions,
)
from physiflow.envs.tracking import BEYONDMIMIC_START_NOISE, StartNoise
from physiflow.eval.tracking import evaluate_tracker
from physiflow.modules.checkpoint import read_checkpoint_config
from physiflow.modules.tracker import MotionTracker, TrackerConfig
from physiflow.motion import TASKS, MotionLibrary, read_clips, synthesize
from physiflow.trainers.tracker import WORLD_VARIANTS, TrackerTrainConfig, TrackerTrainer, world_log_prefix

DEFAULT_CLIPS = Path("..") / "shared" / "reference" / "motions" / "g1_moves"


# %%
def general_motions(clips_dir: Path | None, synth_seeds: int, val_real: int, seed: int):
    """Train/validation libraries: real clips (some held out) + synthesized motions of every task."""
    synthesized = [synthesize(task, seed=s).clip for task in TASKS for s in range(synth_seeds)]
    real = [c.grounded(window_seconds=0.5) for c in read_clips(clips_dir)] if clips_dir is not None and \
        clips_dir.is_dir() else []  # grounded phase by phase: retargeted clips drift in height
    if real:
        library = MotionLibrary(real, with_bodies=False)
        train_real, val_real_lib = library.split(val_real / len(real), seed=seed)
        return (MotionLibrary(train_real.clips + synthesized, with_bodies=False), val_real_lib)
    print(f"no real clips at {clips_dir}: training on synthesized motions only")
    return MotionLibrary(synthesized, with_bodies=False), MotionLibrary(synthesized[:4], with_bodies=False)


def shipped_tracker(config: TrackerTrainConfig) -> MotionTracker:
    """The shipped student (and its teacher), widened with zero weights for the anchor inputs it lacks."""
    tracker = MotionTracker.load(SHIPPED_STUDENT)
    wanted = TrackerConfig.for_task(config.task_config())
    count = wanted.student_dim - tracker.config.student_dim
    if tracker.config.anchor_observation == "none" and count > 0:
        at = tracker.config.student_dim  # the anchor error follows the student's reference features
        tracker = tracker.with_inputs_inserted(student_at=at, teacher_at=at, count=count, config=wanted)
    return tracker


def motion_family(name: str) -> str:
    """The family of a library clip by its name: the task of a synthesized motion (``<task>_<seed>``, mirrored or
    not), ``planned_<task>`` of a planned one (``planned_<task>_<seed>``), else ``"real"``."""
    planned = is_planned(name)
    base = name[len(PLANNED_PREFIX):] if planned else name
    task = next((task for task in TASKS if base.startswith(f"{task}_")), None)
    if task is None:
        return "real"
    return f"{PLANNED_PREFIX}{task}" if planned else task


def system_plans(episodes: int, seed: int, system_dir: Path | None, out: Path) -> list:
    """The shipped (or ``system_dir``'s) system's planned motion on ``episodes`` kinematic scenes per task (env
    seeds from ``seed``; :func:`~physiflow.data.planned_motions.planned_motions`), kept in
    ``OUT/planned_motions.safetensors`` and read from there while the settings are the same."""
    path = out / "planned_motions.safetensors"
    about = {"system": "shipped" if system_dir is None else str(system_dir), "episodes": episodes, "seed": seed}
    if path.is_file() and planned_motions_about(path) == about:
        return read_planned_motions(path)
    from physiflow.modules.system import PhysiFlowSystem

    clips = planned_motions(PhysiFlowSystem.load(system_dir), episodes=episodes, seed=seed)
    write_planned_motions(clips, path, about=about)
    print(f"planned motions: {len(clips)} clips of the system's kinematic episodes into {path}")
    return clips


def task_motions(synth_seeds: int, offset: int = 100):
    clips = [synthesize(task, seed=offset + s).clip for task in TASKS for s in range(synth_seeds)]
    return MotionLibrary(clips, with_bodies=False)


# %%
def train_config(phase: str, args) -> TrackerTrainConfig:
    """The phase's configuration under the chosen recipe (the peers' defaults, or the paper's)."""
    make = TrackerTrainConfig if args.recipe == "peers" else TrackerTrainConfig.paper
    return make(phase={"finetune": "student"}.get(phase, phase), num_envs=args.envs, steps_per_env=args.steps,
                total_frames=args.max_frames, seed=args.seed, collector=args.collector,
                anchor_observation=args.anchor_observation, bc_start=args.bc_start, bc_end=args.bc_end,
                backend=args.backend, device=args.device, world_every_minutes=args.world_every,
                world_episodes=args.world_episodes, world_variant=args.world_variant,
                start_noise=start_noise(args.start_position_noise),
                assist_frames=None if args.assist_frames is None else tuple(args.assist_frames),
                **({"contacts": "full"} if args.backend == "warp" else {}))  # warp: the full contact model only


def start_noise(position_m: float | None) -> StartNoise:
    """The peers' start-state noise, with the root's x and y moved by up to ``position_m`` (m) where given, so
    that episodes also start off the reference's place and the tracker learns to walk back onto it."""
    if position_m is None:
        return BEYONDMIMIC_START_NOISE
    return dataclasses.replace(BEYONDMIMIC_START_NOISE, position=(position_m, position_m,
                                                                  BEYONDMIMIC_START_NOISE.position[2]))


def run_phase(phase: str, library, val, out: Path, minutes: float, args, tracker=None) -> MotionTracker:
    config = train_config(phase, args)
    trainer = TrackerTrainer(library, config, out / phase, tracker=tracker, eval_library=val,
                             world_system=world_system(config.world_variant, args.world_system))
    if args.resume and (out / phase / "checkpoints" / f"{config.phase}_state.safetensors").is_file():
        trainer.load_checkpoint(out / phase / "checkpoints")
        print(f"{phase}: resumed at {trainer.frames} frames")
    if minutes > 0:  # 0 minutes: use the (resumed) checkpoint as it is
        row = trainer.train(max_minutes=minutes)
        print(f"{phase}: {json.dumps(row)}")
        plot_world_success(out / phase / "logs" / config.phase, out / phase / "world_success.png")
    return trainer.tracker


def world_system(variant: str, folder: Path | None):
    """The system whose planner the world check runs (``None`` under the ground-truth motion)."""
    if variant == "ground_truth_motion":
        return None
    from physiflow.modules.system import PhysiFlowSystem

    return PhysiFlowSystem.load(folder)


def ship_peers(checkpoint: Path, val, out: Path) -> None:
    """Ship a peers'-recipe checkpoint: evaluate it (new task motions, held-out real clips) into
    ``OUT/report.json``, copy it to the package's student and the shipped system's tracker, and drop the old
    recipe's teacher (this recipe has none: the checkpoint holds its privileged critic)."""
    tracker = MotionTracker.load(checkpoint)
    _, metadata = read_checkpoint_config(checkpoint, kind="MotionTracker")
    report = {"checkpoint": checkpoint.name, "frames": metadata.get("frames"),
              "student_on_new_task_motions": evaluate_tracker(tracker, task_motions(2, offset=1000).clips),
              "student_on_held_out_real": evaluate_tracker(tracker, val.clips)}
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.json").write_text(json.dumps(report, indent=2))
    print(json.dumps({k: v["summary"] for k, v in report.items() if isinstance(v, dict)}))
    for target in (SHIPPED_STUDENT, SHIPPED_SYSTEM / "tracker.safetensors"):
        shutil.copy(checkpoint, target)
    SHIPPED_STUDENT.with_name("tracker_teacher.safetensors").unlink(missing_ok=True)
    shutil.copy(out / "report.json", SHIPPED_STUDENT.with_name("tracker_report.json"))


def plot_world_success(log_dir: Path, path: Path) -> None:
    """Nine-task success in physics (and the share of falls) against training frames, from the CSV logs: the
    ground-truth motion's checks and those through a system's planner (``physiflow_world_*``) where logged."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [f"{world_log_prefix(v)}world_{what}" for v in WORLD_VARIANTS for what in ("success", "falls")]
    curves = {name: _csv_curve(log_dir / "scalars" / f"{name}.csv") for name in names}
    curves = {name: curve for name, curve in curves.items() if len(curve[0])}
    if not curves:
        return
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for name, (frames, values) in curves.items():
        ax.plot(frames, values, marker="o", label=name)
    ax.set(xlabel="training frames", ylabel="share of episodes", ylim=(0, 1), title="nine tasks in physics")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _csv_curve(path: Path) -> tuple[list[float], list[float]]:
    if not path.is_file():
        return [], []
    rows = [line.split(",") for line in path.read_text().splitlines() if line.strip()]
    return [float(r[0]) for r in rows], [float(r[1]) for r in rows]


# %%
if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("outputs/tracker"))
    parser.add_argument("--clips", type=Path, default=DEFAULT_CLIPS, help="CSV clips (g1_moves layout, 60 fps)")
    parser.add_argument("--envs", type=int, default=TrackerTrainConfig.num_envs)
    parser.add_argument("--steps", type=int, default=TrackerTrainConfig.steps_per_env)
    parser.add_argument("--max-frames", type=int, default=50_000_000)
    parser.add_argument("--assist-frames", type=int, nargs=2, metavar=("FIRST", "LAST"),
                        help="an assistive pelvis wrench toward the reference on the clips with a seat, at full "
                             "strength until frame FIRST, then falling linearly to none at frame LAST "
                             "(TrackerTrainConfig.assist_frames, PelvisAssist)")
    parser.add_argument("--teacher-minutes", type=float, default=20.0)
    parser.add_argument("--student-minutes", type=float, default=10.0)
    parser.add_argument("--finetune-minutes", type=float, default=5.0)
    parser.add_argument("--synth-seeds", type=int, default=4)
    parser.add_argument("--val-real", type=int, default=10, help="real clips held out for evaluation")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--replay-general", action="store_true",
                        help="fine-tune on task motions and the general ones together (keeps the real clips tracked)")
    parser.add_argument("--collector", choices=("async", "sync"), default="async",
                        help="async: envs step in a second process during the update; sync: on-policy, in-process")
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--backend", choices=("mujoco", "warp"), default="mujoco",
                        help="the physics: C MuJoCo on threads, or one MuJoCo Warp model (the warp extra)")
    parser.add_argument("--device", default="cpu", help="env, tracker and update device (cuda with --backend warp)")
    parser.add_argument("--from-shipped", action="store_true",
                        help="fine-tune the shipped student (widened for the anchor inputs) instead of training anew")
    parser.add_argument("--anchor-observation", choices=("pose", "orientation", "none"), default="pose",
                        help="anchor error in the student input ('orientation': without state estimation)")
    parser.add_argument("--bc-start", type=float, default=TrackerTrainConfig.bc_start)
    parser.add_argument("--bc-end", type=float, default=TrackerTrainConfig.bc_end)
    parser.add_argument("--ship", action="store_true", help="copy the final checkpoints into the package")
    parser.add_argument("--ship-checkpoint", type=Path, default=None,
                        help="the peers' recipe: ship this checkpoint without training (default with --ship: "
                             "OUT/ppo/checkpoints/best_ppo.safetensors after training)")
    parser.add_argument("--recipe", choices=("peers", "paper"), default="peers",
                        help="peers: one asymmetric PPO stage (armature gains, per-joint action scales); "
                             "paper: teacher -> student -> fine-tune with the shipped student's settings")
    parser.add_argument("--minutes", type=float, default=30.0, help="the peers' recipe: minutes of training")
    parser.add_argument("--no-mirror", dest="mirror", action="store_false",
                        help="the peers' recipe without the motions' mirror images (left and right swapped)")
    parser.add_argument("--family-share", action="store_true",
                        help="the peers' recipe: each task's synthesized motions and the real clips an equal share of "
                             "the samples (adaptive sampling within each family; MotionLibrary.set_clip_groups)")
    parser.add_argument("--world-every", type=float, default=10.0,
                        help="minutes between nine-task ground-truth-motion evaluations in physics (0: off)")
    parser.add_argument("--start-position-noise", type=float, default=None, metavar="M",
                        help="start episodes up to M (m) off the reference in x and y (default: the peers' "
                             f"{BEYONDMIMIC_START_NOISE.position[0]} m; TrackerTrainConfig.start_noise)")
    parser.add_argument("--planned-episodes", type=int, default=0, metavar="N",
                        help="the peers' recipe: add the system's planned motion of N kinematic scenes per task "
                             "(and their mirror images) to the training motions, each task's a family of its own "
                             "under --family-share (0: none)")
    parser.add_argument("--planned-seed", type=int, default=5000, help="the first env seed of those scenes")
    parser.add_argument("--planned-system", type=Path, default=None,
                        help="the system folder whose planner makes them (default: the shipped system)")
    parser.add_argument("--world-variant", choices=WORLD_VARIANTS, default=TrackerTrainConfig.world_variant,
                        help="what the world check runs: the ground-truth motion, or a planning variant of "
                             "--world-system with the tracker being trained as its controller (its best policy: "
                             "best_ppo_<variant>.safetensors)")
    parser.add_argument("--world-system", type=Path, default=None,
                        help="the system folder of a planning --world-variant (default: the shipped system)")
    parser.add_argument("--world-episodes", type=int, default=TrackerTrainConfig.world_episodes,
                        help="episodes per task of each of those evaluations (the best checkpoint is kept by their "
                             "mean; one episode per task selects noisily)")
    args = parser.parse_args()
    if args.start_position_noise is not None and args.start_position_noise < 0:
        parser.error(f"--start-position-noise must be >= 0 (m), got {args.start_position_noise}")
    if args.planned_episodes < 0:
        parser.error(f"--planned-episodes must be >= 0, got {args.planned_episodes}")

    library, val = general_motions(args.clips, args.synth_seeds, args.val_real, args.seed)
    if args.recipe == "peers":  # one asymmetric PPO stage on general and task motions (and their mirror images)
        if args.ship_checkpoint is None:
            clips = library.clips + task_motions(args.synth_seeds).clips
            if args.planned_episodes:
                clips += system_plans(args.planned_episodes, args.planned_seed, args.planned_system, args.out)
            both = MotionLibrary(clips + ([c.mirrored() for c in clips] if args.mirror else []), with_bodies=False)
            if args.family_share:
                families = [motion_family(name) for name in both.names]
                both.set_clip_groups(families)
                print("samples per family:", {k: round(v, 3) for k, v in both.group_shares(families).items()})
            run_phase("ppo", both, val, args.out, args.minutes, args)
        if args.ship or args.ship_checkpoint is not None:
            ship_peers(args.ship_checkpoint or args.out / "ppo" / "checkpoints" / "best_ppo.safetensors", val,
                       args.out)
        raise SystemExit(0)
    if args.from_shipped:
        teacher = student = shipped_tracker(TrackerTrainConfig(anchor_observation=args.anchor_observation))
    else:
        teacher = run_phase("teacher", library, val, args.out, args.teacher_minutes, args)
        student = run_phase("student", library, val, args.out, args.student_minutes, args, tracker=teacher)
    general_eval = evaluate_tracker(student, val.clips)
    finetune_library = task_motions(args.synth_seeds)
    if args.replay_general:
        finetune_library = MotionLibrary(finetune_library.clips + library.clips, with_bodies=False)
    finetuned = run_phase("finetune", finetune_library, val, args.out, args.finetune_minutes, args, tracker=student)
    task_eval = evaluate_tracker(finetuned, task_motions(2, offset=1000).clips)
    report = {"student_general_on_held_out_real": general_eval, "student_finetuned_on_new_task_motions": task_eval,
              "student_finetuned_on_held_out_real": evaluate_tracker(finetuned, val.clips),  # the shipped one
              "args": {k: str(v) for k, v in vars(args).items()}}
    (args.out / "report.json").write_text(json.dumps(report, indent=2))
    print(json.dumps({k: v["summary"] for k, v in report.items() if isinstance(v, dict) and "summary" in v}))
    if args.ship:
        SHIPPED_STUDENT.parent.mkdir(parents=True, exist_ok=True)
        finetuned.save(SHIPPED_STUDENT, extra={"phase": "student"})
        teacher.save(SHIPPED_STUDENT.with_name("tracker_teacher.safetensors"), extra={"phase": "teacher"})
        shutil.copy(args.out / "report.json", SHIPPED_STUDENT.with_name("tracker_report.json"))
