"""``python -m physiflow.eval NAME ...``: evaluations (``tracking``, ``tasks``, ``intent``, ``planner``) and
``table`` (one Table II from several ``tasks`` results)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from physiflow.bench import positive_float, positive_int
from physiflow.checkpoints import SHIPPED_STUDENT, SHIPPED_SYSTEM

# Heavy modules (torch, MuJoCo, transformers) are imported only once the arguments are parsed and checked, so
# that --help and usage errors answer at once.


def _shown(path: Path) -> str:
    """``path`` as the JSON records it: the shipped system as ``"shipped"``, any other as given."""
    return "shipped" if Path(path).resolve() == SHIPPED_SYSTEM.resolve() else str(path)


def _tracking(args: argparse.Namespace) -> dict:
    from physiflow.eval.tracking import evaluate_tracker
    from physiflow.modules.tracker import MotionTracker
    from physiflow.motion import read_clips, synthesize

    tracker = MotionTracker.load(args.checkpoint)
    result = {"checkpoint": str(args.checkpoint), "policy": args.policy, "timestep": args.timestep,
              "contacts": args.contacts, "solver": args.solver}
    physics = {"policy": args.policy, "timestep": args.timestep, "contacts": args.contacts, "solver": args.solver}
    if args.clips is not None:
        clips = read_clips(args.clips, fps=args.fps)
        clips = [c.grounded(window_seconds=0.5) for c in clips] if args.ground else clips
        result.update(evaluate_tracker(tracker, clips, **physics))
    if args.synthesized > 0:
        per_task = {}
        for task in args.tasks:
            motions = [synthesize(task, seed=10_000 + s).clip for s in range(args.synthesized)]
            per_task[task] = evaluate_tracker(tracker, motions, **physics)["summary"]
        result["synthesized_per_task"] = per_task
    return result


def _print_tracking(result: dict) -> None:
    rows = [(r["clip"], r["success"], r["body_pos_error_mm"], r["joint_error_rad"]) for r in result.get("rows", [])]
    rows += [(f"[{task}]", s["success_rate"], s["body_pos_error_mm"], s["joint_error_rad"])
             for task, s in result.get("synthesized_per_task", {}).items()]
    print(f"{'clip':32s} {'success':>8s} {'body mm':>9s} {'joint rad':>10s}")
    for name, success, body, joint in rows:
        print(f"{name:32s} {float(success):8.2f} {body:9.1f} {joint:10.3f}")
    if "summary" in result:
        s = result["summary"]
        print(f"success_rate {s['success_rate']:.3f}  body_pos_error_mm {s['body_pos_error_mm']:.1f}  "
              f"joint_error_rad {s['joint_error_rad']:.3f}  anchor_success_rate {s['anchor_success_rate']:.3f}  "
              f"anchor_pos_error_end_m {s['anchor_pos_error_end_m']:.3f}  "
              f"heading_error_end_rad {s['heading_error_end_rad']:.3f}")


def task_system(system: Path | None, tracker: Path | None):
    """What ``eval tasks`` runs: the system folder, with the ``tracker`` checkpoint as its controller where both
    are given, or the tracker alone on the ground-truth motion (:class:`GroundTruthSystem`)."""
    from physiflow.modules.system import GroundTruthSystem, PhysiFlowSystem
    from physiflow.modules.tracker import MotionTracker

    if system is None:
        return GroundTruthSystem(MotionTracker.load(tracker))
    loaded = PhysiFlowSystem.load(system)
    return loaded if tracker is None else loaded.with_tracker(MotionTracker.load(tracker))


def _tasks(args: argparse.Namespace) -> dict:
    from physiflow.eval.tasks import evaluate_tasks

    system = task_system(args.system, args.tracker)
    if args.planning_anchor is not None:
        system.hierarchy = dataclasses.replace(system.hierarchy, condition_on=args.planning_anchor)
    if args.odometry is not None:
        system.hierarchy = dataclasses.replace(system.hierarchy, odometry=args.odometry)
    if args.planning_leash is not None:
        system.hierarchy = dataclasses.replace(system.hierarchy, planning_leash_m=args.planning_leash)
    rows = evaluate_tasks(system, args.out, variants=args.variants, modes=args.modes, tasks=args.tasks,
                          episodes=args.episodes, seed=args.seed, pushes=args.pushes, videos=args.videos,
                          workers=args.workers)
    print((args.out / "table2.md").read_text())
    episodes = json.loads((args.out / "episodes.json").read_text())
    return {"system": _shown(args.system) if args.system else None,
            "tracker": str(args.tracker) if args.tracker else None,
            "episodes": args.episodes, "seed": args.seed, "pushes": args.pushes,
            "planning_anchor": system.hierarchy.condition_on, "planning_leash_m": _leash(system.hierarchy),
            "odometry": system.hierarchy.odometry, "rows": rows, "episode_records": episodes}


def _leash(hierarchy) -> float | None:
    """The leash of a ``"leashed"`` planning anchor (m), ``None`` for the other anchors (which have none)."""
    return hierarchy.planning_leash_m if hierarchy.condition_on == "leashed" else None


def _add_tasks_parser(sub) -> None:
    tasks = sub.add_parser("tasks", help="the nine-task evaluation (Table II) of a trained system")
    tasks.add_argument("--system", type=Path, default=None,
                       help="folder written by PhysiFlowSystem.save (default: the shipped system, unless --tracker "
                            "is given)")
    tasks.add_argument("--tracker", type=Path, default=None,
                       help="this tracker checkpoint as the controller: alone on the ground-truth motion (the "
                            "ground_truth_motion variant), or with --system in that system in place of its own")
    tasks.add_argument("--episodes", type=positive_int, default=5, help="seeded episodes per task")
    tasks.add_argument("--seed", type=int, default=0)
    tasks.add_argument("--pushes", type=float, default=0.0,
                       help="push the robot every 2-4 s by up to this horizontal velocity (m/s); default none")
    tasks.add_argument("--variants", nargs="+", default=None,
                       help="physiflow, no_stage4, no_curriculum, ground_truth_motion, leverb (default: these five), "
                            "or the diagnostic oracle_intent (the flow model and tracker driven by a perfect intent)")
    tasks.add_argument("--modes", nargs="+", default=None, help="kinematic, open_loop, physics (default: all)")
    tasks.add_argument("--tasks", nargs="+", default=None, help="names of physiflow.motion.TASKS (default: all nine)")
    tasks.add_argument("--planning-anchor", default=None,
                       help="where each chunk is planned from: robot, reference, reanchored or leashed "
                            "(HierarchyConfig.condition_on; default: the system's)")
    tasks.add_argument("--planning-leash", type=positive_float, default=None,
                       help="how far (m) the leashed anchor may lead the robot (HierarchyConfig.planning_leash_m; "
                            "default: the system's); only with the leashed anchor")
    tasks.add_argument("--odometry", default=None,
                       help="whose progress the intent reads: robot (measured) or anchor (the planning anchor's; "
                            "HierarchyConfig.odometry; default: the system's)")
    tasks.add_argument("--videos", nargs="*", default=["navigate_sit", "raise_arm"],
                       help="tasks whose first physics episode is filmed (PhysiFlow and the ground-truth motion) into "
                            "OUT/videos; 'all' for the nine, 'none' (or no name) to film nothing (default: "
                            "navigate_sit raise_arm)")
    tasks.add_argument("--workers", type=positive_int, default=1,
                       help="processes running the (variant, mode, task) runs side by side (the same records)")
    tasks.add_argument("--out", type=Path, default=Path("outputs/eval_tasks"))
    tasks.add_argument("--json", type=Path, required=True)


def _check_tasks_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Names checked against the package's lists (imported only now), defaults filled in; exit 2 on a bad one."""
    from physiflow.modules.hierarchy import ODOMETRY_SOURCES, PLANNING_ANCHORS
    from physiflow.modules.system import KNOWN_VARIANTS, MODES, VARIANTS
    from physiflow.motion import TASKS

    if args.planning_anchor is not None and args.planning_anchor not in PLANNING_ANCHORS:
        parser.error(f"--planning-anchor: unknown {args.planning_anchor!r}; expected one of {list(PLANNING_ANCHORS)}")
    if args.planning_leash is not None and args.planning_anchor != "leashed":
        parser.error("--planning-leash: only the leashed anchor has a leash; add --planning-anchor leashed")
    if args.odometry is not None and args.odometry not in ODOMETRY_SOURCES:
        parser.error(f"--odometry: unknown {args.odometry!r}; expected one of {list(ODOMETRY_SOURCES)}")

    args.videos = {("all",): list(TASKS), ("none",): []}.get(tuple(args.videos), args.videos)
    unknown = [t for t in args.videos if t not in TASKS]
    if unknown:
        parser.error(f"--videos: unknown {unknown}; expected 'all', 'none' or some of {list(TASKS)}")
    for name, known, default in (("variants", KNOWN_VARIANTS, VARIANTS), ("modes", MODES, MODES),
                                 ("tasks", TASKS, TASKS)):
        given = getattr(args, name)
        unknown = [v for v in given or () if v not in known]
        if unknown:
            parser.error(f"--{name}: unknown {unknown}; expected some of {list(known)}")
        setattr(args, name, list(given) if given else list(default))
    if not args.pushes >= 0:
        parser.error(f"--pushes must be >= 0 m/s, got {args.pushes}")
    if args.system is None and args.tracker is not None:
        others = [v for v in args.variants if v != "ground_truth_motion"]
        if others and "--variants" in (sys.argv if args.argv is None else args.argv):
            parser.error(f"variants {others} need a system (with --tracker only ground_truth_motion runs)")
        args.variants = ["ground_truth_motion"]
    elif args.system is None:
        args.system = SHIPPED_SYSTEM


def _intent(args: argparse.Namespace) -> dict:
    from physiflow.eval.intent import evaluate_intent
    from physiflow.modules.system import PhysiFlowSystem

    system = PhysiFlowSystem.load(args.system)
    result = evaluate_intent(system.intent, args.out, episodes=args.episodes, probe_episodes=args.probe_episodes,
                             siglip=system.siglip, workers=args.workers)
    result["system"] = _shown(args.system)
    for name, value in result["metrics"].items():
        print(f"{name:26s} {value: .4f}")
    for task, value in result["goal_probe_r2_per_task"].items():
        print(f"goal_probe_r2[{task}]".ljust(26) + f" {value: .4f}")
    return result


def _planner(args: argparse.Namespace) -> dict:
    from physiflow.eval.planner import evaluate_planner
    from physiflow.modules.system import PhysiFlowSystem

    system = PhysiFlowSystem.load(args.system)
    result = evaluate_planner(system, args.out, episodes=args.episodes, seed=args.seed, tasks=args.tasks,
                              workers=args.workers)
    result["system"] = _shown(args.system)
    for name in ("ceiling_posterior", "ceiling_prior", "ceiling_posterior_min", "z_sensitivity", "z_follow"):
        print(f"{name:24s} {result[name]: .4f}")
    for task, value in result["ceiling_posterior_per_task"].items():
        prior = result["ceiling_prior_per_task"][task]
        print(f"ceiling_posterior[{task}]".ljust(24) + f" {value: .4f}  prior {prior:.4f}")
    return result


def _add_planner_parser(sub) -> None:
    planner = sub.add_parser("planner", help="the planner's ceiling on held-out episodes, scene-free: the flow "
                                             "model in closed loop on the CVAE's posterior and prior latents")
    planner.add_argument("--system", type=Path, default=SHIPPED_SYSTEM, help="system folder (default: the shipped one)")
    planner.add_argument("--episodes", type=positive_int, default=27, help="held-out episodes (the tasks in turn)")
    planner.add_argument("--seed", type=int, default=None, help="dataset seed (default: the evaluation's own)")
    planner.add_argument("--tasks", nargs="+", default=None, help="names of physiflow.motion.TASKS (default: all nine)")
    planner.add_argument("--workers", type=positive_int, default=2, help="processes generating the episodes")
    planner.add_argument("--out", type=Path, default=Path("outputs/eval_planner"), help="where episodes are cached")
    planner.add_argument("--json", type=Path, required=True)


def _checked_tasks(parser: argparse.ArgumentParser, given: list[str] | None) -> list[str]:
    """``--tasks`` checked against :data:`~physiflow.motion.TASKS` (all nine when not given); exit 2 on a bad name."""
    from physiflow.motion import TASKS

    unknown = [t for t in given or () if t not in TASKS]
    if unknown:
        parser.error(f"--tasks: unknown {unknown}; expected some of {list(TASKS)}")
    return list(given) if given else list(TASKS)


def _check_planner_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Unknown tasks and a system folder without a flow model are refused before any work (exit 2)."""
    from physiflow.eval.planner import PLANNER_SEED
    from physiflow.modules.checkpoint import read_json

    args.tasks = _checked_tasks(parser, args.tasks)
    args.seed = PLANNER_SEED if args.seed is None else args.seed
    try:
        files = read_json(args.system / "system.json", what="the system's index").get("files", {})
    except ValueError as error:
        parser.error(f"--system: {error}")
    if "flow" not in files:
        parser.error(f"--system {args.system}: the system has no flow model (system.json lists {sorted(files)})")


def _table(args: argparse.Namespace) -> dict:
    from physiflow.eval.tasks import merge_results, plot_table, write_table

    results = []
    for path in args.results:
        try:
            results.append(json.loads(path.read_text()))
        except (OSError, json.JSONDecodeError) as error:
            raise SystemExit(f"{path}: not an `eval tasks` JSON result ({error})") from error
        if "episode_records" not in results[-1]:
            raise SystemExit(f"{path}: not an `eval tasks` JSON result (no 'episode_records')")
    try:
        rows = merge_results(results, [str(p) for p in args.results])
    except ValueError as error:
        raise SystemExit(str(error)) from error
    write_table(rows, args.out)
    plot_table(rows, args.out / "table2.png")
    print((args.out / "table2.md").read_text())
    keys = ("system", "tracker", "episodes", "seed", "pushes", "planning_anchor", "planning_leash_m", "odometry")
    return {"sources": [{"path": str(p), **{k: r.get(k) for k in keys}} for p, r in zip(args.results, results,
                                                                                           strict=True)],
            "rows": rows}


def _add_table_parser(sub) -> None:
    table = sub.add_parser("table", help="one Table II (table2.md/.csv/.json/.png) from several `eval tasks` "
                                         "JSON results with the same episodes, seed, pushes and planning anchor")
    table.add_argument("results", type=Path, nargs="+", help="`eval tasks --json` files, rows kept in this order")
    table.add_argument("--out", type=Path, default=Path("outputs/table2"))
    table.add_argument("--json", type=Path, required=True)


def _add_intent_parser(sub) -> None:
    intent = sub.add_parser("intent", help="Table I metrics, z_use_gap and goal_probe_r2 of a system's intent CVAE "
                                           "on freshly generated held-out episodes")
    intent.add_argument("--system", type=Path, default=SHIPPED_SYSTEM, help="system folder (default: the shipped one)")
    intent.add_argument("--episodes", type=positive_int, default=45, help="test episodes (the nine tasks in turn)")
    intent.add_argument("--probe-episodes", type=positive_int, default=90,
                        help="other held-out episodes the goal probe is fitted on")
    intent.add_argument("--workers", type=positive_int, default=2, help="processes generating the episodes")
    intent.add_argument("--out", type=Path, default=Path("outputs/eval_intent"), help="where the datasets are cached")
    intent.add_argument("--json", type=Path, required=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m physiflow.eval", description=__doc__)
    sub = parser.add_subparsers(dest="name", required=True)
    tracking = sub.add_parser("tracking", help="closed-loop tracking of CSV clips and/or synthesized motions")
    tracking.add_argument("--clips", type=Path, help="folder of CSV clips (g1_moves layout)")
    tracking.add_argument("--fps", type=positive_float, default=60.0, help="frame rate of the CSV clips")
    tracking.add_argument("--ground", action="store_true",
                          help="ground each clip phase by phase first (grounded(window_seconds=0.5))")
    tracking.add_argument("--checkpoint", type=Path, default=SHIPPED_STUDENT)
    tracking.add_argument("--policy", choices=("student", "teacher"), default="student")
    tracking.add_argument("--timestep", type=positive_float, default=0.001,
                          help="physics/PD period (default 1 kHz); 0.02 s must be a multiple of it")
    tracking.add_argument("--synthesized", type=int, default=0, help="also evaluate N synthesized motions per task")
    tracking.add_argument("--tasks", nargs="+", default=None,
                          help="the tasks of --synthesized (names of physiflow.motion.TASKS; default: all nine)")
    tracking.add_argument("--contacts", default="full", help="contact preset: full (the model) or pairs (training's)")
    tracking.add_argument("--solver", default="exact", help="solver preset: exact (the model's) or fast (training's)")
    tracking.add_argument("--json", type=Path, required=True)
    _add_tasks_parser(sub)
    _add_intent_parser(sub)
    _add_planner_parser(sub)
    _add_table_parser(sub)
    args = parser.parse_args(argv)
    args.argv = argv
    if args.json.is_dir():
        parser.error(f"--json {args.json} is a folder; give a file path")
    if args.name == "tasks":
        _check_tasks_arguments(parser, args)
    if args.name == "planner":
        _check_planner_arguments(parser, args)
    if args.name == "tasks":
        result = _tasks(args)
    elif args.name == "planner":
        result = _planner(args)
    elif args.name == "intent":
        result = _intent(args)
    elif args.name == "table":
        result = _table(args)
    else:
        if args.synthesized < 0:
            parser.error(f"--synthesized must be >= 0, got {args.synthesized}")
        steps = 0.02 / args.timestep
        if abs(steps - round(steps)) > 1e-9:
            parser.error(f"--timestep {args.timestep}: the 0.02 s control period must be a multiple of it")
        if args.clips is None and args.synthesized == 0:
            parser.error("tracking needs --clips DIR and/or --synthesized N")
        args.tasks = _checked_tasks(parser, args.tasks)
        from physiflow.envs.contacts import check_physics_presets

        try:
            check_physics_presets(contacts=args.contacts, solver=args.solver)
        except ValueError as error:
            parser.error(str(error))
        result = _tracking(args)
        _print_tracking(result)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2))
    print(f"written to {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
