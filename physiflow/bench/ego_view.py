"""``ego_view`` benchmark: the share of navigation episodes whose goal object is in the first ego image, over
a grid of camera pitches and fields of view (closed form: the pinhole projection of the synthesized episodes'
first frames, no rendering)."""

from __future__ import annotations

import argparse

import numpy as np

from physiflow.bench import BenchResult, positive_int, register
from physiflow.envs.scene_layout import camera_pitch_deg, ego_view_contains, goal_object_point, set_camera
from physiflow.motion import synthesize
from physiflow.motion.tasks import TASKS
from physiflow.robot.g1 import EGO_CAMERA, load_g1_model

NAVIGATION = ("navigation_long", "navigation_short", "navigate_sit", "navigate_circle")


def _floats(text: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--episodes", type=positive_int, default=50, help="synthesized episodes per task")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--pitches", type=_floats, default=[10.0, 20.0, 25.0, 30.0, 47.6], help="degrees down")
    parser.add_argument("--fovys", type=_floats, default=[58.0, 75.0, 90.0], help="vertical fields of view")


def goal_view_share(model, episodes: list[tuple[str, dict, np.ndarray]], *, pitch_deg: float,
                    fovy_deg: float) -> dict[str, float]:
    """Per task, the share of ``episodes`` (task, metadata, first qpos) whose goal object the ego camera sees."""
    set_camera(model, EGO_CAMERA, pitch_deg=pitch_deg, fovy_deg=fovy_deg)
    seen: dict[str, list[bool]] = {}
    for task, metadata, qpos in episodes:
        seen.setdefault(task, []).append(ego_view_contains(model, qpos, goal_object_point(metadata)))
    return {task: float(np.mean(hits)) for task, hits in seen.items()}


@register("ego_view", _add_arguments)
def run(args: argparse.Namespace) -> BenchResult:
    """Share of navigation episodes with the goal object in the first ego frame, per pitch and field of view."""
    model = load_g1_model()  # its own copy: the sweep re-aims the camera
    mount = {"pitch_deg": camera_pitch_deg(model, EGO_CAMERA), "fovy_deg": float(model.cam_fovy[model.camera(
        EGO_CAMERA).id])}
    episodes = []
    for task in NAVIGATION:
        for i in range(args.episodes):
            motion = synthesize(task, seed=args.seed + TASKS.index(task) * 100_000 + i)
            episodes.append((task, motion.metadata, motion.clip.qpos[0]))
    rows, figures = [], {"mount_pitch_deg": mount["pitch_deg"], "mount_fovy_deg": mount["fovy_deg"]}
    for pitch in args.pitches:
        for fovy in args.fovys:
            share = goal_view_share(model, episodes, pitch_deg=pitch, fovy_deg=fovy)
            mean = float(np.mean(list(share.values())))
            rows.append({"pitch_deg": pitch, "fovy_deg": fovy, "navigation_share": mean,
                         **{task: share[task] for task in NAVIGATION}})
            figures[f"share[pitch={pitch:g},fovy={fovy:g}]"] = mean
    return BenchResult(figures=figures, rows=rows, notes=[f"{args.episodes} episodes per task, seed {args.seed}; the "
                                                          f"G1 MJCF's mount: {mount['pitch_deg']:.1f} deg down, "
                                                          f"fovy {mount['fovy_deg']:g}"])
