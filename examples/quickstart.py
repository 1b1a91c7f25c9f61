# %% [markdown]
# # physiflow quickstart
#
# The main job of the README's first command, on built-in defaults (a few minutes on a laptop CPU):
#
# 1. physiflow's own Unitree G1 stands under the default PD servos (physics and PD at 1 kHz);
# 2. a task motion is synthesized ("walk to the chair and sit down"), laid out in a randomised VLA scene and
#    replayed kinematically with the ego and exo cameras;
# 3. the shipped student tracker (when present) tracks a synthesized motion in closed loop with physics;
# 4. a report folder gets videos, pictures and `summary.json`.
#
# The brains still missing from this demo (the intent CVAE, the hierarchical policy and the nine-task
# evaluation) arrive with their issues.

# %%
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import torch
from tqdm import tqdm

from physiflow.envs import NO_RANDOMIZATION, make_dm_env
from physiflow.eval.tracking import SHIPPED_STUDENT
from physiflow.render import fast_renderer, render_view, write_image, write_video
from physiflow.robot import EGO_CAMERA, TRACK_CAMERA, add_ground_plane, attach_pd_servos, g1_spec


# %%
def stand_demo(out_dir: Path, *, seconds: float = 4.0, fps: int = 25) -> dict[str, object]:
    """Stand the G1 from its ``stand`` keyframe for ``seconds`` and write video, image and summary."""
    spec = g1_spec()
    add_ground_plane(spec)
    attach_pd_servos(spec)
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("stand").id)
    renderer = fast_renderer(model, height=360, width=480)
    steps_per_frame = round(1.0 / (fps * model.opt.timestep))
    frames, heights = [], []
    for _ in tqdm(range(round(seconds * fps)), desc="standing", unit="frame"):
        mujoco.mj_step(model, data, nstep=steps_per_frame)
        heights.append(float(data.qpos[2]))
        frames.append(render_view(renderer, data, TRACK_CAMERA))
    write_video(out_dir / "stand.mp4", frames, fps=fps)
    write_image(out_dir / "ego.png", render_view(fast_renderer(model), data, EGO_CAMERA))
    write_image(out_dir / "stand.png", frames[-1])
    return {"simulated_s": round(data.time, 6), "pelvis_start_m": float(model.key("stand").qpos[2]),
            "pelvis_min_m": min(heights), "pelvis_end_m": heights[-1]}


# %%
def scene_replay(out_dir: Path, *, task: str = "navigate_sit", seed: int = 3, image_size: int = 224) -> dict:
    """Replay a synthesized task motion kinematically in a randomised scene; ego | exo video at 10 Hz."""
    env = make_dm_env("scene", seed=seed, scene_task=task, mode="kinematic", from_pixels=True,
                      image_size=image_size)
    timestep = env.reset()
    frames = []
    with tqdm(desc=f"scene replay ({task})", unit="step") as bar:
        while not timestep.last():
            timestep = env.step(timestep.observation["reference/future"][0])
            if env.task.step_index % 5 == 0:
                views = timestep.observation
                frames.append(np.concatenate([views["pixels/ego"], views["pixels/exo"]], 1))
            bar.update()
    write_video(out_dir / f"scene_{task}.mp4", frames, fps=10)
    write_image(out_dir / f"scene_{task}.png", frames[len(frames) // 2])
    return {"task": task, "instruction": env.task.motion.instruction, "scene": env.task.layout.scene,
            "success": bool(timestep.observation["success"][0]), **env.task.evaluate()}


# %%
def tracker_demo(out_dir: Path, *, task: str = "turn_left", seed: int = 7) -> dict:
    """Track a synthesized motion in closed loop with the shipped student (1 kHz PD, no randomisation)."""
    if not SHIPPED_STUDENT.is_file():
        return {"skipped": f"no shipped tracker at {SHIPPED_STUDENT}"}
    from physiflow.modules.tracker import MotionTracker
    from physiflow.motion import synthesize

    tracker = MotionTracker.load(SHIPPED_STUDENT)
    clip = synthesize(task, seed=seed).clip
    env = make_dm_env("tracking", motions=[clip], randomization=NO_RANDOMIZATION, random_start=False,
                      adaptive_sampling=False)
    renderer = fast_renderer(env.physics.model.ptr, height=240, width=320)
    timestep, frames, errors = env.reset(), [], []
    with torch.no_grad():
        while not timestep.last():
            obs = torch.as_tensor(timestep.observation["student"], dtype=torch.float32)
            timestep = env.step(tracker.student_head(obs)[0].numpy().astype(np.float64))
            errors.append(float(timestep.observation["metrics"][1]))
            if env.task.frame % 2 == 0:
                frames.append(render_view(renderer, env.physics.data.ptr, TRACK_CAMERA))
    write_video(out_dir / f"tracking_{task}.mp4", frames, fps=25)
    return {"task": task, "completed": bool(timestep.discount == 1.0), "steps": env.task.frame,
            "clip_steps": len(env.task.reference) - 1, "body_pos_error_mm": 1e3 * float(np.mean(errors))}


# %%
if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("outputs/quickstart"), help="report folder")
    parser.add_argument("--seconds", type=float, default=4.0)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    summary = {"stand": stand_demo(args.out, seconds=args.seconds), "scene": scene_replay(args.out),
               "tracker": tracker_demo(args.out)}
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    assert np.isfinite(summary["stand"]["pelvis_end_m"])
