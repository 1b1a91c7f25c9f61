"""Stage-4 data: the student tracker run in closed loop on task motions, recorded at 10 Hz."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDict

from physiflow.collectors.motion_chunks import task_latents
from physiflow.envs import NO_RANDOMIZATION, make_dm_env
from physiflow.envs.base import PROPRIO_DIM
from physiflow.motion.synth import SynthesizedMotion
from physiflow.motion.tasks import TASKS


def collect_tracker_rollouts(tracker, motions: Sequence[SynthesizedMotion], *, horizon: int = 10, every: int = 5,
                             timestep: float = 0.005, latents: torch.Tensor | None = None) -> TensorDict:
    """Samples every ``every`` control steps: ``proprio`` (the student's proprioception history),
    ``state`` (reference state, heading frame), ``motion`` (next ``horizon`` reference frames), ``motion_mask``,
    ``z_vl`` and ``task_id``; the episode stops where the tracker fails."""
    latents = task_latents() if latents is None else latents
    rows: dict[str, list] = {k: [] for k in ("proprio", "state", "motion", "mask", "task")}
    for motion in motions:
        clip = motion.clip
        env = make_dm_env("tracking", motions=[clip], seed=0, randomization=NO_RANDOMIZATION, random_start=False,
                          adaptive_sampling=False, timestep=timestep, **tracker.config.tracking_contract())
        windows, valid = clip.future_windows(horizon, frame="heading")
        history = env.task.config.history * PROPRIO_DIM
        timestep_ = env.reset()
        with torch.no_grad():
            while not timestep_.last():
                frame = env.task.frame
                if frame % every == 0 and frame < clip.num_frames:
                    rows["proprio"].append(timestep_.observation["student"][:history])
                    rows["state"].append(clip.state_heading[frame])
                    rows["motion"].append(windows[frame])
                    rows["mask"].append(valid[frame])
                    rows["task"].append(TASKS.index(motion.metadata["task"]))
                obs = torch.as_tensor(timestep_.observation["student"], dtype=torch.float32)
                timestep_ = env.step(tracker.student_head(obs)[0].numpy().astype(np.float64))
    task = torch.as_tensor(rows["task"])
    return TensorDict({
        "proprio": torch.as_tensor(np.array(rows["proprio"]), dtype=torch.float32),
        "state": torch.as_tensor(np.array(rows["state"]), dtype=torch.float32),
        "motion": torch.as_tensor(np.array(rows["motion"]), dtype=torch.float32),
        "motion_mask": torch.as_tensor(np.array(rows["mask"])),
        "task_id": task, "z_vl": latents[task].float(),
    }, batch_size=[len(task)])  # fmt: skip
