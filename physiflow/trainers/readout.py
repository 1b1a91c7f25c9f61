"""The planner on the task oracle's features, and the intent's readout into them (:mod:`physiflow.modules.readout`).

* :func:`oracle_flow_stage`: stage 3's recipe (:func:`~physiflow.trainers.system.train_flow_stage`) on synthesized
  task motions conditioned on :func:`~physiflow.motion.tasks.task_oracle` instead of the intent's latents: no views
  are rendered, so it trains in minutes on any number of motions.
* :func:`fit_task_readout`: the readout from a trained intent's outputs (:func:`intent_outputs`) on a VLA dataset's
  samples to their oracle features (:meth:`~physiflow.data.vla_dataset.VLADataset.oracle`), judged on held-out episodes.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tqdm import tqdm

from physiflow.data.motion_chunks import motion_chunk_dataset
from physiflow.losses.common import total_loss
from physiflow.losses.readout import TaskReadoutLoss
from physiflow.modules.flow import MotionFlowMatcher
from physiflow.modules.intent import IntentCVAE
from physiflow.modules.readout import TaskReadout, TaskReadoutConfig
from physiflow.motion import TASKS, synthesize
from physiflow.trainers.intent import encode_samples
from physiflow.trainers.system import SystemTrainingConfig, train_flow_stage


def synthesized_task_motions(seeds: int, *, wander_deg: float = 40.0, first_seed: int = 0) -> list:
    """``seeds`` motions per task (synthesizer seeds ``first_seed ...``); every other walk starts off the goal's
    direction (within ``wander_deg``), so that turning toward a goal that is not ahead is in the data."""
    return [synthesize(task, seed=s, path_wander_deg=wander_deg if s % 2 else 0.0)
            for task in tqdm(TASKS, desc="synthesize") for s in range(first_seed, first_seed + seeds)]


def oracle_flow_stage(motions, config: SystemTrainingConfig, logger) -> tuple[MotionFlowMatcher, list]:
    """Stage 3 (``config``'s flow fields) on the oracle features of ``motions`` (windows every 2 frames): the flow
    model and its loss curve."""
    data = motion_chunk_dataset(motions, stride=2, oracle=True, frame_stride=config.flow_frame_stride)
    return train_flow_stage(data, config, logger)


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
                logger.log_scalar(f"readout_{key}", float(value), step=step)
    readout.eval()
    with torch.no_grad():
        report = {f"{split}_{metric}": float(loss(part)[metric]) for split, part in (("train", train), ("val", val))
                  for metric in ("task_accuracy", "goal_error_m")}
        report["val_per_task"] = _per_task(loss, val)
    return readout, report | {"train_samples": len(train), "val_samples": len(val), "val_episodes": len(held)}


def _per_task(loss: TaskReadoutLoss, data: TensorDict) -> dict[str, dict[str, float]]:
    """``task_accuracy`` and ``goal_error_m`` of the samples of each task in ``data``."""
    task = data["oracle"][:, : len(TASKS)].argmax(dim=-1)
    out = {}
    for i, name in enumerate(TASKS):
        part = data[task == i]
        if len(part):
            metrics = loss(part)
            out[name] = {"task_accuracy": float(metrics["task_accuracy"]), "samples": len(part),
                         **({"goal_error_m": float(metrics["goal_error_m"])} if loss.readout.goal_mask[i] else {})}
    return out
