"""Off-screen rendering and media output shared by demos, evaluations and dataset generation.

Set ``MUJOCO_GL=egl`` (or ``osmesa``) before importing mujoco on a machine without a display.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import imageio.v2 as imageio
import mujoco
import numpy as np


def fast_renderer(model: mujoco.MjModel, *, height: int = 224, width: int = 224) -> mujoco.Renderer:
    """A :class:`mujoco.Renderer` with shadows, reflections and multi-sampling off (faster on CPU GL).

    Note: sets ``model.vis.quality.offsamples = 0`` (no MSAA) on the given model.
    """
    model.vis.quality.offsamples = 0
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, height)
    renderer = mujoco.Renderer(model, height=height, width=width)
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
    return renderer


def render_view(renderer: mujoco.Renderer, data: mujoco.MjData, camera: str | int) -> np.ndarray:
    """One ``uint8 [H, W, 3]`` image of ``data`` from ``camera``."""
    renderer.update_scene(data, camera=camera)
    return renderer.render()


def write_video(path: str | Path, frames: Iterable[np.ndarray], *, fps: float) -> Path:
    """Write ``uint8 [H, W, 3]`` frames as an H.264 MP4 (imageio-ffmpeg) and return the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with imageio.get_writer(path, fps=fps, codec="libx264", quality=7, macro_block_size=1) as writer:
        for frame in frames:
            writer.append_data(frame)
    return path


def write_image(path: str | Path, image: np.ndarray) -> Path:
    """Write one ``uint8 [H, W, 3]`` image (format from the suffix, e.g. ``.png``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.imwrite(path, image)
    return path
