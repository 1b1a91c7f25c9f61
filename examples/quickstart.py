# %% [markdown]
# # physiflow quickstart
#
# The main job of the README's first command, on built-in defaults:
#
# 1. physiflow's own Unitree G1 stands under the default PD servos (physics and PD at 1 kHz);
# 2. a task motion is synthesized ("walk to the chair and sit down"), laid out in a randomised VLA scene and
#    replayed kinematically with the ego and exo cameras;
# 3. the shipped system (`PhysiFlowSystem.load()`: intent CVAE, task readout, goal pointer, flow model, tracker and the
#    LeVERB-style baseline, trained as `physiflow/checkpoints/system/README.md` records) does the nine tasks in seeded
#    scenes: PhysiFlow in physics and kinematically, the tracker on the ground-truth motion, and the baseline;
# 4. a report folder: `table2.md`/`.csv`/`.json`, `table2.png`, ego | exo | tracking videos, pictures and
#    `summary.json`.
#
# `--train` runs the four stages at a small scale first (`physiflow.trainers.system.train_system`: the shipped
# tracker, a generated VLA dataset and the intent CVAE with tiny SigLIP towers, the compact flow model,
# stage-4 fine-tuning through the tracker, the LeVERB-style baseline by DAgger) and evaluates that system
# instead, with its learning curves.

# %%
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
from tqdm import tqdm

from physiflow.envs import make_dm_env
from physiflow.eval.tasks import evaluate_tasks
from physiflow.modules.system import PhysiFlowSystem
from physiflow.render import fast_renderer, render_view, write_image, write_video
from physiflow.robot import EGO_CAMERA, TRACK_CAMERA, add_ground_plane, attach_pd_servos, g1_spec
from physiflow.trainers.system import SystemTrainingConfig, plot_training, train_system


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
def small_scale_system(out_dir: Path):
    """The four stages and the baseline at a small scale (the ``--train`` path); writes the learning curves."""
    config = SystemTrainingConfig(episodes=18, intent_steps=240, flow_steps=500, finetune_steps=20,
                                  leverb_iterations=2, leverb_frames=400)
    system, report = train_system(out_dir / "training", config)
    plot_training(report, out_dir / "learning_curves.png")
    return system, report["seconds"]


# %%
if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("outputs/quickstart"), help="report folder")
    parser.add_argument("--seconds", type=float, default=4.0)
    parser.add_argument("--episodes", type=int, default=1, help="evaluation episodes per task")
    parser.add_argument("--workers", type=int, default=2, help="processes running the evaluation's runs")
    parser.add_argument("--train", action="store_true",
                        help="train a small-scale system first and evaluate it instead of the shipped one")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    summary = {"stand": stand_demo(args.out, seconds=args.seconds), "scene": scene_replay(args.out)}
    if args.train:
        system, summary["training_seconds"] = small_scale_system(args.out)
    else:
        system = PhysiFlowSystem.load()
    rows = evaluate_tasks(system, args.out, variants=("physiflow", "ground_truth_motion", "leverb"),
                          modes=("kinematic", "physics"), episodes=args.episodes,
                          videos=("navigation_short", "navigate_sit", "raise_arm"), workers=args.workers)
    summary["table2_average"] = {r["method"]: r["average"] for r in rows}
    print((args.out / "table2.md").read_text())
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    assert np.isfinite(summary["stand"]["pelvis_end_m"]) and len(rows) == 5
