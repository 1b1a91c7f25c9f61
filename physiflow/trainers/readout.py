"""The planner on the task oracle's features, and the intent's readout into them (:mod:`physiflow.modules.readout`).

* :func:`oracle_flow_stage`: stage 3's recipe (:func:`~physiflow.trainers.system.train_flow_stage`) on synthesized
  task motions conditioned on :func:`~physiflow.motion.tasks.task_oracle` instead of the intent's latents: no views
  are rendered, so it trains in minutes on any number of motions.
* :func:`fit_task_readout`: the readout from a trained intent's outputs (:func:`intent_outputs`) on a VLA dataset's
  samples to their oracle features (:meth:`~physiflow.data.vla_dataset.VLADataset.oracle`, in the readout's frames:
  :func:`readout_targets`), judged on held-out episodes.
* :func:`closed_loop_readout_samples`: the same inputs and targets where the system itself drives (DAgger for the
  readout: the views a robot meets once it leaves the ground-truth path).
"""

from __future__ import annotations

import contextlib

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tqdm import tqdm

from physiflow.collectors.tracker_rollouts import collect_tracker_rollouts
from physiflow.data.motion_chunks import STILL_START_KEPT, motion_chunk_dataset, still_start_frames
from physiflow.losses.common import total_loss
from physiflow.losses.readout import TaskReadoutLoss
from physiflow.modules.chunking import frames_before
from physiflow.modules.flow import MotionFlowMatcher
from physiflow.modules.intent import IntentCVAE
from physiflow.modules.readout import TaskReadout, TaskReadoutConfig, current_frame_tasks
from physiflow.motion import TASKS, synthesize
from physiflow.motion.synth import RESUMABLE, SynthesisError
from physiflow.motion.tasks import NUM_TASKS, ORACLE_DIM, PROGRESS_ORACLE_DIM, task_oracle, task_spec
from physiflow.robot.conventions import quat_yaw, rot6d_to_quat
from physiflow.trainers.intent import encode_samples
from physiflow.trainers.system import SystemTrainingConfig, train_flow_stage


def synthesized_task_motions(seeds: int, *, wander_deg: float = 40.0, circle_wobble: float = 0.0,
                             approach_miss_m: float = 0.0, loop_overshoot: float = 0.0, turn_pause: float = 0.0,
                             resumes: int = 0, resume_tasks: tuple[str, ...] = RESUMABLE, first_seed: int = 0) -> list:
    """``seeds`` motions per task (synthesizer seeds ``first_seed ...``); every other walk starts off the goal's
    direction (within ``wander_deg``), so that turning toward a goal that is not ahead is in the data, every other
    loop around an item swells and shrinks by up to ``circle_wobble`` of its radius, so that going on round with
    the item off square is too, and every other walk to a chair or a circled item ends up to ``approach_miss_m``
    off its spot and shuffles onto it, and every other turn on the spot stops part of the way round for up to
    ``turn_pause`` seconds (:class:`~physiflow.motion.synth.GaitParams`); every loop goes on ``loop_overshoot`` of a
    turn past its start. Then
    ``resumes`` more motions of each of ``resume_tasks`` (seeds ``first_seed ...``; a seed that cannot be built is
    skipped for the next) start from a standstill part of the way through (the synthesizer's ``resume``), so that
    going on after a stop is in the data too."""
    if resumes < 0:
        raise ValueError(f"resumes must be >= 0, got {resumes}")
    unknown = [t for t in resume_tasks if t not in RESUMABLE]
    if unknown:
        raise ValueError(f"resume_tasks: {unknown} cannot be resumed; expected some of {list(RESUMABLE)}")
    odd = {"path_wander_deg": wander_deg, "circle_wobble": circle_wobble, "approach_miss_m": approach_miss_m,
           "turn_pause": turn_pause}
    every = {"loop_overshoot": loop_overshoot}
    motions = [synthesize(task, seed=s, **every, **(odd if s % 2 else {}))
               for task in tqdm(TASKS, desc="synthesize") for s in range(first_seed, first_seed + seeds)]
    for task in resume_tasks:
        motions += _resumed(task, resumes, odd=odd, every=every, first_seed=first_seed)
    return motions


def _resumed(task: str, count: int, *, odd: dict, every: dict, first_seed: int) -> list:
    """``count`` resumed motions of ``task`` from synthesizer seeds ``first_seed ...`` (all with ``every``'s options,
    the odd ones with ``odd``'s too), skipping the rare seed whose motion cannot be built
    (:class:`~physiflow.motion.synth.SynthesisError`)."""
    motions, seed = [], first_seed
    while len(motions) < count:
        with contextlib.suppress(SynthesisError):
            motions.append(synthesize(task, seed=seed, resume=True, **every, **(odd if seed % 2 else {})))
        seed += 1
    return motions


def oracle_flow_stage(motions, config: SystemTrainingConfig, logger, *, progress: bool = False
                      ) -> tuple[MotionFlowMatcher, list]:
    """Stage 3 (``config``'s flow fields) on the oracle features of ``motions`` (windows every 2 frames; with
    ``progress`` the task's progress too, :data:`~physiflow.motion.tasks.PROGRESS_ORACLE_DIM`): the flow model and
    its loss curve; ``config.flow_skip_still_start`` leaves out the motions' opening standstills."""
    data = motion_chunk_dataset(motions, stride=2, oracle=True, progress=progress,
                                frame_stride=config.flow_frame_stride,
                                skip_still_start=config.flow_skip_still_start)
    return train_flow_stage(data, config, logger)


def oracle_stage4_samples(tracker, motions, *, progress: bool = False, skip_still_start: bool = False) -> TensorDict:
    """Stage 4's samples for a flow model trained by :func:`oracle_flow_stage`: the tracker run in physics on each
    of ``motions`` from its start (:func:`~physiflow.collectors.collect_tracker_rollouts`), every recorded sample
    with the oracle features at its frame (``z_vl``: :func:`~physiflow.motion.tasks.task_oracle`, with
    ``progress`` the task's progress since the motion's start) and the frame before its state (``previous``
    ``[1, 38]``, for a motion-context flow). ``skip_still_start`` leaves out the samples of each motion's opening
    standstill but its last :data:`~physiflow.data.motion_chunks.STILL_START_KEPT` frames, as stage 3 did."""
    width = PROGRESS_ORACLE_DIM if progress else ORACLE_DIM
    rollouts = collect_tracker_rollouts(tracker, motions, latents=torch.zeros(NUM_TASKS, width))
    index, frame = rollouts["motion_index"], rollouts["frame"]
    features, previous, first = [], [], []
    for m in motions:
        clip = m.clip
        features.append(torch.as_tensor(task_oracle(m.metadata["task"], m.metadata, clip.root_pos, clip.heading,
                                                    progress=progress), dtype=torch.float32))
        states = torch.as_tensor(clip.state, dtype=torch.float32)
        previous.append(frames_before(states, torch.arange(clip.num_frames), 1))
        first.append(max(still_start_frames(clip.state) - STILL_START_KEPT, 0) if skip_still_start else 0)
    rows = list(zip(index.tolist(), frame.tolist(), strict=True))
    rollouts.set("z_vl", torch.stack([features[i][f] for i, f in rows]))
    rollouts.set("previous", torch.stack([previous[i][f] for i, f in rows]))
    keep = frame >= torch.as_tensor([first[i] for i, _ in rows], dtype=frame.dtype)
    return rollouts[keep]


@torch.no_grad()
def intent_outputs(intent: IntentCVAE, samples: TensorDictBase, inputs: tuple[str, ...], *,
                   batch_size: int = 256) -> torch.Tensor:
    """What a readout with ``inputs`` (:class:`~physiflow.modules.readout.TaskReadoutConfig`) reads of ``intent``
    on ``samples`` (:func:`~physiflow.trainers.intent.prepare_samples`), concatenated: ``[N, width]``."""
    TaskReadoutConfig(inputs=inputs)  # names checked before any work
    intent.eval()
    rows = []
    for part in samples.split(batch_size):
        fused, _, keypoints = encode_samples(intent, part, keypoints=True)
        if "keypoints" in inputs and keypoints is None:
            raise ValueError("inputs name keypoints; the intent's vision tower has none")
        outputs = intent.named_outputs(fused, keypoints, part["odometry"])
        rows.append(torch.cat([outputs[name] for name in inputs], dim=-1))
    return torch.cat(rows)


def readout_targets(at_sample: torch.Tensor, at_start: torch.Tensor, goal_frame: str) -> torch.Tensor:
    """What a readout with ``goal_frame`` is trained on, ``[N, ORACLE_DIM]``: the oracle features at each sample
    (``at_sample``) for the tasks it estimates in the current frame, at its episode's start (``at_start``) for the
    others (:func:`~physiflow.modules.readout.current_frame_tasks`)."""
    if at_sample.shape != at_start.shape:
        raise ValueError(f"at_sample and at_start differ in shape: {tuple(at_sample.shape)}, {tuple(at_start.shape)}")
    current = current_frame_tasks(goal_frame)[at_sample[:, :NUM_TASKS].argmax(dim=-1)]
    return torch.where(current[:, None], at_sample, at_start)


@torch.no_grad()
def closed_loop_readout_samples(system, *, tasks: tuple[str, ...], episodes: int, seed: int, every: int = 5,
                                mode: str = "kinematic", progress: bool = True) -> dict[str, torch.Tensor]:
    """DAgger data for the readout of ``system`` (a :class:`~physiflow.modules.system.PhysiFlowSystem` with one):
    the system drives ``episodes`` scenes of each task in ``mode`` (scene seeds from ``seed``), and every
    ``every`` control steps the intent's outputs that the readout reads are recorded with the readout's targets
    where the robot is (:func:`readout_targets`: the oracle at its pose, or at the episode's start).

    Returns ``z [N, intent_dim]``, ``oracle [N, ORACLE_DIM]`` and ``episode [N]`` (0 ... for the episodes run)."""
    from torchrl.envs.utils import step_mdp

    from physiflow.envs import make_env
    from physiflow.modules.hierarchy import hierarchical_env
    from physiflow.modules.intent import INTENT_IN_KEYS, IntentPrior

    if system.readout is None:
        raise ValueError("system has no readout to collect samples for")
    prior, inputs = IntentPrior(system.intent, tokenizer=system.tokenizer).eval(), system.readout.config.inputs
    policy = system.policy("physiflow", mode)
    rows: dict[str, list[torch.Tensor]] = {"z": [], "oracle": [], "episode": []}
    for t, task in enumerate(tqdm(tasks, desc="readout DAgger", disable=not progress)):
        env = hierarchical_env(make_env("scene", num_envs=episodes, scene_task=task, mode=mode, from_pixels=True,
                                        **system.scene_views, seed=seed), policy)
        td = env.reset()
        metadata = [e.task.motion.metadata for e in env.base_env.envs]
        start, finished, step = None, torch.zeros(episodes, dtype=torch.bool), 0
        while not finished.all():
            if step % every == 0:
                at_pose = _oracle_at(task, metadata, td["observation", "state"].reshape(episodes, -1))
                start = at_pose if start is None else start
                outputs = prior.outputs(*(td[k] for k in INTENT_IN_KEYS))
                live = ~finished
                rows["z"].append(torch.cat([outputs[n] for n in inputs], dim=-1)[live])
                rows["oracle"].append(readout_targets(at_pose, start, system.readout.config.goal_frame)[live])
                rows["episode"].append(torch.arange(episodes)[live] + t * episodes)
            td = env.step(policy(td).set("_step", ~finished.reshape(-1, 1)))
            finished |= td["next", "done"].reshape(-1).cpu()
            td = step_mdp(td)
            step += 1
        env.close()
    return {k: torch.cat(v) for k, v in rows.items()}


def _oracle_at(task: str, metadata: list, robots: torch.Tensor) -> torch.Tensor:
    """The oracle features ``[B, ORACLE_DIM]`` of ``task`` at the robots' world states ``[B, 38]``."""
    heading = quat_yaw(rot6d_to_quat(robots[:, 3:9].double())).numpy()
    xy = robots[:, :2].double().numpy()
    rows = [task_oracle(task, m, xy[i : i + 1], heading[i : i + 1])[0] for i, m in enumerate(metadata)]
    return torch.as_tensor(np.stack(rows), dtype=torch.float32)


def fit_task_readout(z: torch.Tensor, oracle: torch.Tensor, episode: torch.Tensor, *, steps: int = 3000,
                     batch_size: int = 256, lr: float = 1e-3, val_fraction: float = 0.2, seed: int = 0,
                     config: TaskReadoutConfig | None = None, logger=None) -> tuple[TaskReadout, dict]:
    """Fit a :class:`TaskReadout` (``config``; default: sized for ``z``) on intent outputs ``z [N, D]``
    (:func:`intent_outputs`) and their oracle features ``oracle [N, ORACLE_DIM]``; a ``val_fraction`` of the
    episodes (``episode [N]``) is held out. Returns the readout and its report: the held-out ``task_accuracy`` and
    ``goal_error_m``, overall and per task (with the training ones and the sample counts)."""
    if not (len(z) == len(oracle) == len(episode)):
        raise ValueError(f"z, oracle and episode have different lengths {len(z)}, {len(oracle)}, {len(episode)}")
    if not 0 < val_fraction < 1:
        raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction}")
    generator = torch.Generator().manual_seed(seed)
    episodes = episode.unique()
    held = episodes[torch.randperm(len(episodes), generator=generator)[: max(1, round(val_fraction * len(episodes)))]]
    is_val = torch.isin(episode, held)
    data = TensorDict({"z_vl": z.detach().float(), "oracle": oracle.float()}, batch_size=[len(z)])
    train, val = data[~is_val], data[is_val]
    torch.manual_seed(seed)
    readout = TaskReadout(config or TaskReadoutConfig(intent_dim=z.shape[1]))
    loss = TaskReadoutLoss(readout)
    optimizer = torch.optim.Adam(readout.parameters(), lr=lr)
    for step in tqdm(range(steps), desc="task readout"):
        batch = train[torch.randint(len(train), (batch_size,), generator=generator)]
        out = loss(batch)
        optimizer.zero_grad()
        total_loss(out).backward()
        optimizer.step()
        if logger is not None and step % 100 == 0:
            for key, value in out.items():
                logger.log_scalar(f"readout_{key}", float(value.detach()), step=step)
    readout.eval()
    train_figures = evaluate_readout(readout, train["z_vl"], train["oracle"])
    val_figures = evaluate_readout(readout, val["z_vl"], val["oracle"])
    report = {f"{split}_{metric}": figures[metric] for split, figures in (("train", train_figures),
                                                                        ("val", val_figures))
              for metric in ("task_accuracy", "goal_error_m")}
    return readout, report | {"val_per_task": val_figures["per_task"], "train_samples": len(train),
                              "val_samples": len(val), "val_episodes": len(held)}


@torch.no_grad()
def evaluate_readout(readout: TaskReadout, z: torch.Tensor, oracle: torch.Tensor) -> dict:
    """``task_accuracy`` and ``goal_error_m`` of ``readout`` on intent outputs ``z [N, D]`` against their targets
    ``oracle [N, ORACLE_DIM]``, overall and ``per_task`` (with each task's sample count)."""
    loss = TaskReadoutLoss(readout)
    data = TensorDict({"z_vl": z.float(), "oracle": oracle.float()}, batch_size=[len(z)])
    metrics = loss(data)
    task = oracle[:, :NUM_TASKS].argmax(dim=-1)
    per_task = {}
    for i, name in enumerate(TASKS):
        part = data[task == i]
        if len(part):
            figures = loss(part)
            goal = {"goal_error_m": float(figures["goal_error_m"])} if task_spec(name).goal is not None else {}
            per_task[name] = {"task_accuracy": float(figures["task_accuracy"]), "samples": len(part), **goal}
    return {"task_accuracy": float(metrics["task_accuracy"]), "goal_error_m": float(metrics["goal_error_m"]),
            "per_task": per_task}
