# %% [markdown]
# # physiflow quickstart
#
# The main job of the README's first command. For now it loads physiflow's own Unitree G1,
# stands it under the default joint PD servos (physics and PD at 1 kHz) and writes what happened:
# a video from the tracking camera, a picture from the head (ego) camera and the pelvis height.
# Later stages of the project (tracker, CVAE, flow matching, evaluation) extend this script.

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
    video = write_video(out_dir / "stand.mp4", frames, fps=fps)
    ego = write_image(out_dir / "ego.png", render_view(fast_renderer(model), data, EGO_CAMERA))
    write_image(out_dir / "stand.png", frames[-1])
    summary = {"simulated_s": data.time, "pelvis_start_m": float(model.key("stand").qpos[2]),
               "pelvis_min_m": min(heights), "pelvis_end_m": heights[-1], "video": str(video), "ego": str(ego)}
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


# %%
if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("outputs/quickstart"), help="report folder")
    parser.add_argument("--seconds", type=float, default=4.0)
    args = parser.parse_args()
    result = stand_demo(args.out, seconds=args.seconds)
    print(json.dumps(result, indent=2))
    assert np.isfinite(result["pelvis_end_m"])
