"""The planner's ceiling, scene-free: does the flow model carry a latent's intent into motion?

Fresh held-out episodes are generated (kinematic replay of synthesized task motions in randomised scenes, the
intent's image size). Along each episode's ground-truth motion the intent CVAE's latents are recorded at every
planning step (10 Hz): the **posterior** (given the true future, what the CVAE's decoder reproduces it from)
and the **prior** (from the robot's own views and the instruction, what inference has). The hierarchy then
runs kinematically in closed loop on each latent sequence from the episode's first state (each chunk planned
from the last executed frame, ``execute`` frames of each), and the task's predicate judges the executed
trajectory (:func:`~physiflow.motion.tasks.evaluate_task`).

Figures:

* ``ceiling_posterior`` / ``ceiling_prior`` — success on average over the tasks, and per task;
  ``ceiling_posterior_min`` — the worst task's.
* ``z_sensitivity`` — the error of one chunk sampled from the true states with the latents shuffled across
  samples, divided by the error with each sample's own posterior latent (a planner that ignores its latent: 1).
* ``posterior_penetrating_frames``, ``posterior_max_stance_slide_m``, ``posterior_jerk_p99`` — the executed
  motion under the posterior latents as a reference for a tracker (:func:`reference_quality`), mean over episodes.
* ``z_follow`` — how the flow follows its latent: the change that swapping the posterior latents across samples
  makes in the flow's motion over a chunk (frame ``execute``), correlated with the change the same swap makes in
  what the CVAE's decoder reads from the latent (a planner that ignores its latent: 0).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from physiflow.data.vla_dataset import VLADataset, VLADatasetConfig, generate_vla_dataset, views_tag
from physiflow.modules.hierarchy import rollout_chunks
from physiflow.modules.tokenizer import load_tokenizer
from physiflow.motion.clip import MotionClip
from physiflow.motion.quality import check_motion
from physiflow.motion.tasks import TASKS, evaluate_task
from physiflow.robot.conventions import quat_yaw, unpack_state
from physiflow.trainers.intent import encode_samples, posterior_latents, prepare_samples, prior_latents

PLANNER_SEED = 3_004  # a dataset seed no training run of ours uses


def held_out_episodes(root: str | Path, *, episodes: int, seed: int, views: dict, tasks: Sequence[str],
                      workers: int = 2) -> VLADataset:
    """``episodes`` freshly generated episodes of ``tasks`` in turn, every one with the scene ``views``
    (:attr:`IntentCVAE.scene_views`; cached in ``root``)."""
    config = VLADatasetConfig(episodes=episodes, seed=seed, **views, tasks=tuple(tasks),
                              language_only_fraction=0.0)
    return generate_vla_dataset(root, config, workers=workers, progress=False)


def closed_loop_success(flow, dataset: VLADataset, latents: torch.Tensor, *, execute: int, horizon: int,
                        fuse: float = 0.0) -> list[dict]:
    """One record per episode of ``dataset``: the hierarchy run kinematically on the episode's latent sequence
    (``latents [N, D]``, one per sample of ``dataset.data``), judged by the task's predicate."""
    data, episodes = dataset.data, dataset.episodes
    rows = [dataset.episode_rows(e["episode"]) for e in episodes]
    chunks = max(len(r) for r in rows)
    z = torch.stack([latents[torch.cat([r, r[-1:].expand(chunks - len(r))])] for r in rows])  # [E, chunks, D]
    starts = torch.stack([data["state"][r[0]] for r in rows])
    with torch.no_grad():
        frames = rollout_chunks(flow, starts, z, chunks=chunks, execute=execute, fuse=fuse, horizon=horizon)
    records = []
    for i, (episode, r) in enumerate(zip(episodes, rows, strict=True)):
        clip = executed_clip(torch.cat([starts[i : i + 1], frames[i, : len(r) * execute]]))
        result = evaluate_task(episode["task"], clip, episode["metadata"])
        records.append({"episode": episode["episode"], "task": episode["task"], "success": bool(result["success"]),
                        **{k: float(v) for k, v in result.items() if k != "success"}, **reference_quality(clip)})
    return records


def executed_clip(states: torch.Tensor) -> MotionClip:
    """The 50 Hz trajectory of executed world states ``[T, 38]``, as the task predicates judge it."""
    s = unpack_state(states.double())
    return MotionClip(50.0, s.root_pos.numpy(), s.root_quat.numpy(), s.joint_pos.numpy())


def reference_quality(clip: MotionClip) -> dict[str, float]:
    """What a tracker would be asked to follow: the share of frames with a sole corner more than 1 cm into the
    floor, the largest stance-foot slide (m) and the 99th percentile of joint jerk (rad/s^3)."""
    report = check_motion(clip)
    return {"penetrating_frames": float((clip.sole_points[..., 2].min(axis=(1, 2)) < -0.01).mean()),
            "max_stance_slide_m": report.max_stance_slide_m, "jerk_p99": report.jerk_p99}


def root_pauses(clip: MotionClip, *, speed_mps: float = 0.05, yaw_rate_dps: float = 5.0) -> dict[str, float]:
    """Where a trajectory stands still: ``start_delay_s``, how long the root waits before it first moves, and
    ``longest_pause_s``, the longest stretch it stands still between its first and its last move (a planner that
    dwells before the next part of its task). A frame is still when the root moves slower than ``speed_mps``
    (in 3-D, so that sitting down moves) and turns slower than ``yaw_rate_dps``."""
    speed = np.linalg.norm(np.diff(clip.root_pos, axis=0), axis=1) * clip.fps
    yaw = np.unwrap(quat_yaw(torch.tensor(clip.root_quat)).numpy())
    yaw_rate = np.degrees(np.abs(np.diff(yaw))) * clip.fps
    moving = np.flatnonzero((speed >= speed_mps) | (yaw_rate >= yaw_rate_dps))
    if len(moving) == 0:
        return {"start_delay_s": len(speed) / clip.fps, "longest_pause_s": 0.0}
    gaps = np.diff(moving) - 1
    return {"start_delay_s": float(moving[0]) / clip.fps,
            "longest_pause_s": float(gaps.max(initial=0)) / clip.fps}


@torch.no_grad()
def z_sensitivity(flow, states: torch.Tensor, motion: torch.Tensor, mask: torch.Tensor, z: torch.Tensor, *,
                  previous: torch.Tensor | None = None, seed: int = 0) -> float:
    """Chunk error (mean absolute, valid frames) from true ``states [N, 38]`` (heading frame; for a
    motion-context flow with the true frames before them, ``previous [N, K, 38]``) against the true
    motion tokens ``[N, H, 38]`` (:meth:`VLADataset.motion_tokens`) with the latents shuffled across samples,
    divided by the error with ``z [N, D]``
    itself; the same sampling noise in both."""
    shuffled = z[torch.randperm(len(z), generator=torch.Generator().manual_seed(seed))]

    def error(latents):
        torch.manual_seed(seed)
        chunk = flow.sample(latents, states, previous)
        return float(((chunk - motion).abs().mean(-1) * mask).sum() / mask.sum().clamp(min=1))

    return error(shuffled) / error(z)


@torch.no_grad()
def z_follow(flow, intent, samples: TensorDict, states: torch.Tensor, z: torch.Tensor, *, execute: int,
             previous: torch.Tensor | None = None, seed: int = 0) -> float:
    """How the flow follows its latent: the change over a chunk's ``execute`` frames that swapping each sample's
    ``z [N, D]`` for another sample's makes in the flow's motion from ``states [N, 38]``, correlated (pooled over
    samples and the 38 dimensions) with the change the same swap makes in what the intent's decoder reads from
    the latent (the sum of its first ``execute`` increments). The same sampling noise in both flow calls; a
    planner that ignores its latent scores 0."""
    other = z[torch.randperm(len(z), generator=torch.Generator().manual_seed(seed))]
    _, text = encode_samples(intent, samples)

    def executed(latents):
        torch.manual_seed(seed)
        return flow(latents, states, previous)[:, execute - 1]  # the 50 Hz chunk

    def decoded(latents):
        return intent.destandardize(intent.decode(latents, text))[:, :execute].sum(dim=1)

    a, b = executed(z) - executed(other), decoded(z) - decoded(other)
    a, b = a - a.mean(0), b - b.mean(0)
    return float((a * b).sum() / (a.square().sum() * b.square().sum()).sqrt().clamp(min=1e-12))


def evaluate_planner(system, out: str | Path, *, episodes: int = 27, seed: int = PLANNER_SEED,
                     tasks: Sequence[str] = TASKS, workers: int = 2) -> dict:
    """Every figure of the module docstring for ``system`` (a :class:`~physiflow.modules.system.PhysiFlowSystem`
    with a flow model) on ``episodes`` held-out episodes of ``tasks`` (cached under ``out``)."""
    if system.flow is None:
        raise ValueError("the system has no flow model: the planner evaluation needs one")
    if system.readout is not None:
        raise ValueError("the system plans on a task readout, not on z_vl: the planner evaluation feeds the flow "
                         "model the intent's posterior and prior latents (judge it with `eval tasks`)")
    intent, flow, hierarchy = system.intent, system.flow, system.hierarchy
    views = intent.scene_views
    dataset = held_out_episodes(Path(out) / f"planner_{views_tag(views)}_seed{seed}", episodes=episodes, seed=seed,
                                views=views, tasks=tasks, workers=workers)
    samples = prepare_samples(dataset, load_tokenizer(system.siglip))
    torch.manual_seed(seed)
    latents = {"posterior": posterior_latents(intent, samples), "prior": prior_latents(intent, samples).detach()}
    result = {"episodes": episodes, "seed": seed, "samples": len(samples), "planning_anchor": "reference",
              "execute": hierarchy.execute, "horizon": hierarchy.horizon}
    for name, z in latents.items():
        torch.manual_seed(seed)
        records = closed_loop_success(flow, dataset, z, execute=hierarchy.execute, horizon=hierarchy.horizon,
                                      fuse=hierarchy.fuse)
        per_task = {t: float(np.mean([r["success"] for r in records if r["task"] == t])) for t in tasks}
        result[f"ceiling_{name}"] = float(np.mean(list(per_task.values())))
        result[f"ceiling_{name}_per_task"] = per_task
        result[f"episodes_{name}"] = records
    result["ceiling_posterior_min"] = min(result["ceiling_posterior_per_task"].values())
    for key in ("penetrating_frames", "max_stance_slide_m", "jerk_p99"):
        result[f"posterior_{key}"] = float(np.mean([r[key] for r in result["episodes_posterior"]]))
    data = dataset.data
    motion, mask = dataset.motion_tokens(getattr(flow.config, "frame_stride", 1))
    states, mask = data["state_heading"], mask.float()
    context = flow.config.context_frames
    previous = dataset.previous_frames(context) if context else None
    result["z_sensitivity"] = z_sensitivity(flow, states, motion, mask, latents["posterior"], previous=previous,
                                            seed=seed)
    result["z_follow"] = z_follow(flow, intent, samples, states, latents["posterior"], execute=hierarchy.execute,
                                  previous=previous, seed=seed)
    result["targets"] = {"ceiling_posterior": 0.9, "ceiling_posterior_min": 0.75, "z_sensitivity": 3.0}
    return result
