"""Motion-chunk datasets for the generators: ``(z_vl, s_t, m_{t+1:t+H}, mask)`` from task motions.

Until the intent CVAE (issue 6) provides z_vl, :func:`task_latents` stands in: one fixed Gaussian 256-d
code per task, so the generators can be trained and compared with a conditioning of the right shape.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDict

from physiflow.modules.chunking import frames_after, frames_before
from physiflow.motion.synth import SynthesizedMotion
from physiflow.motion.tasks import NUM_TASKS, task_id, task_oracle


def task_latents(dim: int = 256, *, seed: int = 0) -> torch.Tensor:
    """``[NUM_TASKS, dim]`` fixed unit-variance codes, one per task id (a stand-in for z_vl)."""
    return torch.randn(NUM_TASKS, dim, generator=torch.Generator().manual_seed(seed))


STILL_START_KEPT = 2
"""How many frames of a motion's opening standstill :func:`motion_chunk_dataset` keeps with ``skip_still_start``:
windows that start this close to the first move show a still robot setting off at once."""


def still_start_frames(state: np.ndarray, *, atol: float = 1e-4) -> int:
    """How many opening frames of ``state [T, 38]`` repeat its first frame (the synthesizer's opening idle): the
    index of the first frame that moves, ``T`` for a motion that never does."""
    moving = np.abs(state - state[:1]).max(axis=1) > atol
    return int(np.argmax(moving)) if moving.any() else len(state)


def motion_chunk_dataset(motions: Sequence[SynthesizedMotion], *, horizon: int = 10, stride: int = 5,
                         frame_stride: int = 1, latents: torch.Tensor | None = None,
                         oracle: bool = False, progress: bool = False,
                         skip_still_start: bool = False) -> TensorDict:
    """Windows every ``stride`` frames of each motion: keys ``z_vl`` (``latents [NUM_TASKS, D]`` by task, by
    default :func:`task_latents`; with ``oracle`` the :func:`~physiflow.motion.tasks.task_oracle` features of
    each window's frame instead, ``[ORACLE_DIM]``, or with ``progress`` ``[PROGRESS_ORACLE_DIM]``), ``state``
    (heading frame), ``state_world``, ``motion`` ``[H, 38]`` (heading frame of s_t: the frames ``frame_stride,
    2 * frame_stride, ...`` after it, a generator's tokens for its ``frame_stride``), ``motion_mask``,
    ``task_id``, ``episode`` and ``previous`` ``[1, 38]`` (the frame before s_t, same frame: a motion-context
    generator's input).

    ``skip_still_start`` drops the windows of each motion's opening standstill but its last
    :data:`STILL_START_KEPT` frames (:func:`still_start_frames`). A planner has no clock: trained on windows of a
    standstill that lasts a random while, it learns to stay still with some chance at every replan, wherever it
    stands still; without them, it learns that a still robot sets off."""
    if oracle and latents is not None:
        raise ValueError("latents: oracle features replace the per-task latents; pass one or the other")
    if progress and not oracle:
        raise ValueError("progress: the progress features extend the oracle's; it needs oracle=True")
    latents = task_latents() if latents is None else latents
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("state", "state_world", "motion", "mask", "task", "episode",
                                                    "previous", "oracle")}
    for episode, motion in enumerate(motions):
        clip = motion.clip
        first = max(still_start_frames(clip.state) - STILL_START_KEPT, 0) if skip_still_start else 0
        frames = np.arange(first, clip.num_frames - 1, stride)
        states = torch.as_tensor(clip.state, dtype=torch.float32)
        windows, valid = frames_after(states, torch.as_tensor(frames), horizon, stride=frame_stride)
        parts["state"].append(clip.state_heading[frames])
        parts["state_world"].append(clip.state[frames])
        parts["motion"].append(windows.numpy())
        parts["mask"].append(valid.numpy())
        parts["task"].append(np.full(len(frames), task_id(motion.metadata["task"])))
        parts["episode"].append(np.full(len(frames), episode))
        parts["previous"].append(frames_before(states, torch.as_tensor(frames), 1).numpy())
        if oracle:
            parts["oracle"].append(task_oracle(motion.metadata["task"], motion.metadata, clip.root_pos[frames],
                                               clip.heading[frames], progress=progress))
    task = torch.as_tensor(np.concatenate(parts["task"]))
    data = {
        "state": torch.as_tensor(np.concatenate(parts["state"]), dtype=torch.float32),
        "state_world": torch.as_tensor(np.concatenate(parts["state_world"]), dtype=torch.float32),
        "motion": torch.as_tensor(np.concatenate(parts["motion"]), dtype=torch.float32),
        "motion_mask": torch.as_tensor(np.concatenate(parts["mask"])),
        "task_id": task,
        "episode": torch.as_tensor(np.concatenate(parts["episode"])),
        "z_vl": (torch.as_tensor(np.concatenate(parts["oracle"]), dtype=torch.float32) if oracle
                 else latents[task].float()),
        "previous": torch.as_tensor(np.concatenate(parts["previous"])),
    }
    return TensorDict(data, batch_size=[len(task)])
