"""Stage-4 data: the student tracker run in closed loop on task motions, recorded at 10 Hz."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp

from physiflow.data.motion_chunks import task_latents
from physiflow.envs import NO_RANDOMIZATION, make_env
from physiflow.envs.base import PROPRIO_DIM
from physiflow.motion.library import MotionLibrary
from physiflow.motion.synth import SynthesizedMotion
from physiflow.motion.tasks import task_id


def collect_tracker_rollouts(tracker, motions: Sequence[SynthesizedMotion], *, horizon: int = 10, every: int = 5,
                             timestep: float = 0.005, latents: torch.Tensor | None = None) -> TensorDict:
    """Samples every ``every`` control steps: ``proprio`` (the student's proprioception history),
    ``state`` (reference state, heading frame), ``motion`` (next ``horizon`` reference frames), ``motion_mask``,
    ``z_vl`` (``latents [num_tasks, D]`` indexed by ``task_id``), ``task_id``, and where it was recorded:
    ``motion_index`` (into ``motions``) and ``frame``; an episode stops where the tracker fails.

    All motions run at once in one :class:`~physiflow.envs.TrackingEnv` (one env per motion, from its first
    frame, no randomisation) under the tracker's deterministic student actor."""
    latents = task_latents() if latents is None else latents
    clips = [m.clip for m in motions]
    n = len(clips)
    env = make_env("tracking", num_envs=n, motions=MotionLibrary(clips, with_bodies=False), seed=0,
                   randomization=NO_RANDOMIZATION, random_start=False, adaptive_sampling=False, timestep=timestep,
                   **tracker.config.tracking_contract())
    actor, history = tracker.deterministic_student(), env.config.history * PROPRIO_DIM
    frames, finished = torch.zeros(n, dtype=torch.long), torch.zeros(n, dtype=torch.bool)
    recorded: list[tuple[int, int, torch.Tensor]] = []  # (motion, frame, proprio)
    td = env.reset(TensorDict({"clip_id": torch.arange(n)[:, None]}, batch_size=[n]))
    with torch.no_grad():
        while not finished.all():
            for i in (~finished & (frames % every == 0)).nonzero().reshape(-1).tolist():
                if frames[i] < clips[i].num_frames:
                    recorded.append((i, int(frames[i]), td["observation", "student"][i, :history].clone()))
            td = env.step(actor(td).set("_step", ~finished[:, None]))
            frames[~finished] += 1
            finished |= td["next", "done"].reshape(-1)
            td = step_mdp(td)
    env.close()
    return _chunk_samples(motions, recorded, horizon=horizon, latents=latents)


def _chunk_samples(motions: Sequence[SynthesizedMotion], recorded: list[tuple[int, int, torch.Tensor]], *,
                   horizon: int, latents: torch.Tensor) -> TensorDict:
    """The recorded proprioception with each motion's state and next ``horizon`` frames at the same frame."""
    windows = [m.clip.future_windows(horizon, frame="heading") for m in motions]
    order = sorted(range(len(recorded)), key=lambda r: recorded[r][:2])  # motion by motion, frame by frame
    rows = [recorded[r] for r in order]
    task = torch.as_tensor([task_id(motions[i].metadata["task"]) for i, _, _ in rows], dtype=torch.long)
    return TensorDict({
        "proprio": torch.stack([p for _, _, p in rows]).float(),
        "state": torch.as_tensor(np.array([motions[i].clip.state_heading[f] for i, f, _ in rows]), dtype=torch.float32),
        "motion": torch.as_tensor(np.array([windows[i][0][f] for i, f, _ in rows]), dtype=torch.float32),
        "motion_mask": torch.as_tensor(np.array([windows[i][1][f] for i, f, _ in rows])),
        "task_id": task, "z_vl": latents[task].float(),
        "motion_index": torch.as_tensor([i for i, _, _ in rows]), "frame": torch.as_tensor([f for _, f, _ in rows]),
    }, batch_size=[len(task)])  # fmt: skip
