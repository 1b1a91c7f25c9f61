"""The nine-task evaluation (the paper's Table II): seeded scene episodes per task, variant and mode.

Each episode is a scene of :class:`~physiflow.envs.SceneTask` with the task's success predicate (evaluated
on the executed trajectory at the episode's end; a fall fails it). All episodes of one (variant, mode, task)
run as one batched TorchRL environment (``num_envs = episodes``, env seeds ``seed + i``) under the
variant's :class:`~physiflow.modules.hierarchy.HierarchicalPolicy`. Success rates come with Wilson 95 %
confidence intervals.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import multiprocessing
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np
import torch
from torchrl.envs.utils import step_mdp
from tqdm import tqdm

from physiflow.envs import NO_RANDOMIZATION, make_env
from physiflow.modules.hierarchy import hierarchical_env
from physiflow.modules.system import MODES, VARIANTS, GroundTruthSystem, PhysiFlowSystem, scene_mode
from physiflow.motion.tasks import TASKS
from physiflow.render import fast_renderer, render_view, write_video
from physiflow.robot.g1 import EGO_CAMERA, TRACK_CAMERA


def wilson_interval(successes: int, n: int, *, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (``(0, 1)`` for ``n = 0``)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


class _VideoRecorder:
    """Ego | exo | tracking view of env 0, every ``every`` control steps."""

    def __init__(self, env, *, size: int = 160, every: int = 2):
        self.dm_env = env.base_env.envs[0]
        self.renderer = fast_renderer(self.dm_env.physics.model.ptr, height=size, width=size)
        self.every, self.frames, self.steps = every, [], 0

    def __call__(self) -> None:
        self.steps += 1
        if self.steps % self.every:
            return
        data = self.dm_env.physics.data.ptr
        views = [render_view(self.renderer, data, cam).copy() for cam in (EGO_CAMERA, "exo0", TRACK_CAMERA)]
        self.frames.append(np.concatenate(views, axis=1))


def run_episodes(system: PhysiFlowSystem | GroundTruthSystem, variant: str, mode: str, task: str, *, episodes: int,
                 seed: int = 0, video: Path | None = None, pushes: float = 0.0,
                 trajectories: bool = False) -> list[dict]:
    """``episodes`` seeded episodes of ``task``; one record per episode (success, fell, steps, the predicate's
    figures). ``pushes``: the largest horizontal velocity change (m/s) of a push every 2-4 s (0: none). The
    planner's noise is seeded with ``seed`` too (torch's global generator), so a run is reproducible.
    ``trajectories``: each record also holds the robot's ``"trajectory"`` (``[T, 36]`` qpos per control step, a
    NumPy array), its rate ``"trajectory_fps"`` and the ``"seat"`` of the scene's chair (a
    :class:`~physiflow.motion.clip.Seat` or ``None``)."""
    policy = system.policy(variant, mode)
    torch.manual_seed(seed)
    randomization = dataclasses.replace(NO_RANDOMIZATION, push_velocity=pushes)
    env = hierarchical_env(make_env("scene", num_envs=episodes, scene_task=task, mode=scene_mode(mode),
                                    from_pixels=system.reads_pixels, **system.scene_views, seed=seed,
                                    randomization=randomization, pd_gains=system.tracker.config.pd_gains), policy)
    dm_envs = env.base_env.envs
    recorder = _VideoRecorder(env) if video is not None else None
    finished = torch.zeros(episodes, dtype=torch.bool)
    success, fell = torch.zeros(episodes, dtype=torch.bool), torch.zeros(episodes, dtype=torch.bool)
    steps = torch.zeros(episodes, dtype=torch.long)
    outcomes: list[dict] = [{} for _ in range(episodes)]
    td = env.reset()
    while not finished.all():
        td = env.step(policy(td).set("_step", ~finished.reshape(-1, 1)))  # finished episodes stop stepping
        nxt = td["next"]
        done = nxt["done"].reshape(-1).cpu() & ~finished
        success[done] = nxt["success"].reshape(-1).cpu()[done]
        fell[done] = nxt["fallen"].reshape(-1).cpu()[done] | nxt["diverged"].reshape(-1).cpu()[done]
        for i in torch.nonzero(done).reshape(-1).tolist():
            outcomes[i] = _outcome(dm_envs[i].task.evaluate())
        steps[~finished] += 1
        if recorder is not None and not finished[0]:
            recorder()
        finished |= done
        td = step_mdp(td)
    extra = [{"trajectory": e.task.trajectory, "trajectory_fps": 1.0 / e.task.config.control_dt,
              "seat": e.task.motion.clip.seat} if trajectories else {} for e in dm_envs]
    env.close()
    if recorder is not None:
        write_video(video, recorder.frames, fps=25)
    return [{"task": task, "variant": variant, "mode": mode, "seed": seed + i, "success": bool(success[i]),
             "fell": bool(fell[i]), "steps": int(steps[i]), "outcome": outcomes[i], **extra[i]}
            for i in range(episodes)]


def _outcome(result: dict) -> dict:
    """The task predicate's figures (errors, distances, angles and which test failed) as JSON numbers."""
    return {k: (bool(v) if isinstance(v, (bool, np.bool_)) else float(v)) for k, v in result.items()
            if isinstance(v, (bool, int, float, np.bool_, np.floating, np.integer))}


def summarize(records: Sequence[dict]) -> list[dict]:
    """Table II rows: per (variant, mode), each task's success rate with its Wilson 95 % interval, the
    average over tasks, and the episodes that fell (``falls`` of ``episodes``)."""
    rows = []
    for key in dict.fromkeys((r["variant"], r["mode"]) for r in records):
        row = {"method": f"{key[0]} ({key[1]})", "variant": key[0], "mode": key[1], "tasks": {}}
        for task in TASKS:
            hits = [r["success"] for r in records if (r["variant"], r["mode"]) == key and r["task"] == task]
            if hits:
                lo, hi = wilson_interval(sum(hits), len(hits))
                row["tasks"][task] = {"rate": sum(hits) / len(hits), "ci95": [lo, hi], "n": len(hits)}
        row["average"] = float(np.mean([t["rate"] for t in row["tasks"].values()]))
        falls = [r["fell"] for r in records if (r["variant"], r["mode"]) == key]
        row["falls"], row["episodes"] = int(sum(falls)), len(falls)
        rows.append(row)
    return rows


def write_table(rows: Sequence[dict], out: Path) -> None:
    """``table2.md``, ``table2.csv`` and ``table2.json`` in the paper's layout (tasks as columns)."""
    out.mkdir(parents=True, exist_ok=True)
    tasks = [t for t in TASKS if any(t in r["tasks"] for r in rows)]
    header = ["method", *tasks, "average", "falls"]

    def cell(row, task):
        t = row["tasks"].get(task)
        return "n/a" if t is None else f"{100 * t['rate']:.0f} [{100 * t['ci95'][0]:.0f}, {100 * t['ci95'][1]:.0f}]"

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join([r["method"], *[cell(r, t) for t in tasks], f"{100 * r['average']:.1f}",
                                 f"{r['falls']} / {r['episodes']}"]) + " |" for r in rows]
    n = max((t["n"] for r in rows for t in r["tasks"].values()), default=0)
    lines.append(f"\nSuccess rate (%) [Wilson 95 % interval], {n} seeded episodes per task.")
    (out / "table2.md").write_text("\n".join(lines) + "\n")
    with (out / "table2.csv").open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["method", *[x for t in tasks for x in (t, f"{t}_lo", f"{t}_hi")], "average", "falls",
                         "episodes"])
        for r in rows:
            cells = [x for t in tasks for x in ([r["tasks"][t]["rate"], *r["tasks"][t]["ci95"]] if t in r["tasks"]
                                                 else ["", "", ""])]
            writer.writerow([r["method"], *cells, r["average"], r["falls"], r["episodes"]])
    (out / "table2.json").write_text(json.dumps(list(rows), indent=2))


def merge_results(results: Sequence[dict], names: Sequence[str]) -> list[dict]:
    """The Table II rows (:func:`summarize`) of the episode records of several ``eval tasks`` JSON results
    (``names``: where each came from, for errors), in order; refused when they differ in episodes, seed, pushes,
    planning anchor, its leash (``None`` where a result predates it) or odometry source (``"robot"`` where a result
    predates it), or repeat a (variant, mode, task): one row may come from several files on different tasks."""
    keys = ("episodes", "seed", "pushes", "planning_anchor", "planning_leash_m", "odometry")
    settings = [{"odometry": "robot", "planning_leash_m": None} | {k: r[k] for k in keys if k in r} for r in results]
    first = {k: settings[0].get(k) for k in keys}
    records, seen = [], set()
    for result, setting, name in zip(results, settings, names, strict=True):
        differ = {k: setting.get(k) for k in keys if setting.get(k) != first[k]}
        if differ:
            expected = {k: first[k] for k in differ}
            raise ValueError(f"{name}: {differ} differs from {names[0]}'s {expected}")
        pairs = dict.fromkeys((r["variant"], r["mode"], r["task"]) for r in result["episode_records"])
        repeated = sorted({f"{v} ({m})" for v, m, t in pairs if (v, m, t) in seen})
        if repeated:
            raise ValueError(f"{name}: the rows {repeated} are already in an earlier file on the same tasks")
        seen.update(pairs)
        records += result["episode_records"]
    return summarize(records)


def plot_table(rows: Sequence[dict], path: Path) -> None:
    """Grouped bars: success per task and method, with the 95 % intervals as error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(12, 4))
    width = 0.8 / max(len(rows), 1)
    for i, row in enumerate(rows):
        x = np.arange(len(TASKS)) + i * width
        rate = np.array([row["tasks"].get(t, {"rate": np.nan})["rate"] for t in TASKS])
        lo = np.array([row["tasks"].get(t, {"ci95": [np.nan] * 2})["ci95"][0] for t in TASKS])
        hi = np.array([row["tasks"].get(t, {"ci95": [np.nan] * 2})["ci95"][1] for t in TASKS])
        ax.bar(x, rate, width, yerr=np.stack([rate - lo, hi - rate]), capsize=2, label=row["method"])
    ax.set_xticks(np.arange(len(TASKS)) + 0.4 - width / 2, TASKS, rotation=30, ha="right")
    ax.set(ylabel="success rate", ylim=(0, 1.05), title="nine-task evaluation")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def evaluate_tasks(system: PhysiFlowSystem | GroundTruthSystem, out: str | Path, *, variants: Sequence[str] = VARIANTS,
                   modes: Sequence[str] = MODES, tasks: Sequence[str] = TASKS, episodes: int = 5, seed: int = 0,
                   videos: Sequence[str] = ("navigate_sit", "raise_arm"), progress: bool = True,
                   pushes: float = 0.0, workers: int = 1) -> list[dict]:
    """Run every available (variant, mode) on ``tasks`` and write the table, CSV, JSON, plot and videos of
    the first episode of ``videos`` tasks (PhysiFlow in physics mode) into ``out``; returns the rows.
    ``workers > 1``: the (variant, mode, task) runs go to that many processes (each one thread), with the same
    records as in one process (each run seeds its own noise)."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    out = Path(out)
    combos = [(v, m, t) for v in variants for m in modes for t in tasks if system.available(v, m)]
    runs = [dict(variant=v, mode=m, task=t, episodes=episodes, seed=seed, pushes=pushes,
                 video=out / "videos" / f"{v}_{m}_{t}.mp4" if (
                     v in ("physiflow", "ground_truth_motion") and m == "physics" and t in videos) else None)
            for v, m, t in combos]
    bar = tqdm(total=len(runs), desc="nine-task evaluation", disable=not progress)
    if workers == 1:
        records = []
        for run in runs:
            records += run_episodes(system, **run)
            bar.update()
    else:
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(workers, mp_context=context, initializer=torch.set_num_threads,
                                 initargs=(1,)) as pool:
            futures = [pool.submit(run_episodes, system, **run) for run in runs]
            for future in as_completed(futures):
                future.result()  # a failed run raises here, at once
                bar.update()
            records = [r for future in futures for r in future.result()]
    bar.close()
    rows = summarize(records)
    write_table(rows, out)
    plot_table(rows, out / "table2.png")
    (out / "episodes.json").write_text(json.dumps(records, indent=2))
    return rows
