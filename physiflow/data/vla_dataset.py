"""VLA dataset generation: task motions replayed in randomised scenes, recorded at 10 Hz.

Each episode synthesizes a task motion with its instruction, lays out a scene consistent with it, replays
the motion (kinematically, or through a tracker policy so that what is recorded is what the robot did),
and records every ``record_every`` control steps (10 Hz): ego and exo images (uint8), the 38-d state (world
and heading frame), the future motion ``m_{t+1:t+H}`` of the *executed* trajectory at 50 Hz in the heading
frame with its validity mask, the task's goal point in the robot's heading frame (``goal [2]``,
:func:`~physiflow.motion.tasks.task_goal`; ``goal_valid`` is false for a task without one), task id and
episode id. A fraction of episodes is language-only (no images,
``has_images=False``) for the modality discriminator.

Storage: one ``TensorDict.memmap`` folder per episode, written under a temporary name and renamed into
place when complete, then listed in ``index.json`` (rewritten atomically). An interrupted run leaves a
valid dataset of complete episodes, and a new run resumes after them. ``meta.json`` records counts, seeds,
the task mix, package versions and the throughput. ``workers > 1`` generates episodes in parallel processes.
A reader joins the listed episodes once into ``consolidated/`` (one memory-mapped TensorDict, written under a
temporary name and renamed, rebuilt when the index changes): processes reading the same dataset then share its
pages instead of each holding a copy of every view.
"""

from __future__ import annotations

import functools
import json
import multiprocessing
import os
import shutil
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from importlib import metadata
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from tqdm import tqdm

from physiflow.envs import make_dm_env
from physiflow.envs.config import ControlConfig
from physiflow.envs.scene_layout import (
    EGO_FOVY_DEG,
    EGO_PITCH_DEG,
    check_camera_fovy,
    check_camera_pitch,
    ego_image_points,
    goal_object_point,
    set_camera,
)
from physiflow.modules.checkpoint import read_json
from physiflow.modules.chunking import ODOMETRY_DIM, frames_after, frames_before, heading_to_world, odometry
from physiflow.motion.clip import MotionClip
from physiflow.motion.synth import check_path_wander
from physiflow.motion.tasks import ORACLE_DIM, TASKS, goal_in_heading_frame, task_goal, task_id, task_oracle
from physiflow.robot.conventions import quat_yaw, unpack_state
from physiflow.robot.g1 import EGO_CAMERA, load_g1_model

INDEX, META, CONSOLIDATED = "index.json", "meta.json", "consolidated"


@dataclass
class VLADatasetConfig:
    """What to generate."""

    episodes: int = 18
    seed: int = 0
    horizon: int = 10  # future frames per sample (50 Hz)
    record_every: int = 5  # control steps between samples (5 = 10 Hz)
    image_size: int = 224
    language_only_fraction: float = 0.2
    tasks: tuple[str, ...] = TASKS
    scene: str | None = None
    extra_time: float = 0.5
    ego_pitch_deg: float | None = EGO_PITCH_DEG  # the scenes' ego camera (None: the G1 MJCF's mount)
    ego_fovy_deg: float | None = EGO_FOVY_DEG
    path_wander_deg: float = 0.0  # SceneConfig.path_wander_deg: walks that do not start toward the goal

    def __post_init__(self):
        check_path_wander(self.path_wander_deg)
        if self.episodes < 0:
            raise ValueError(f"episodes must be >= 0, got {self.episodes}")
        if self.ego_pitch_deg is not None:
            check_camera_pitch(self.ego_pitch_deg)
        if self.ego_fovy_deg is not None:
            check_camera_fovy(self.ego_fovy_deg)
        if not 0 <= scene_seed(self.seed, self.episodes) < 2**32:
            raise ValueError(f"seed {self.seed}: the scene seeds seed * {SEED_STRIDE} + episode must stay below "
                             f"2**32 (seed at most {(2**32 - 1 - self.episodes) // SEED_STRIDE})")


SEED_STRIDE = 1_000_003


def views_tag(views: dict) -> str:
    """A folder-name tag of scene ``views`` (``image_size``, ``ego_pitch_deg``, ``ego_fovy_deg``): ``96px`` for
    the G1 MJCF's ego mount, ``96px_ego30_fov90`` otherwise (cached held-out datasets are keyed by it)."""
    tag = f"{views['image_size']}px"
    if views.get("ego_pitch_deg") is not None or views.get("ego_fovy_deg") is not None:
        tag += f"_ego{views.get('ego_pitch_deg')}_fov{views.get('ego_fovy_deg')}"
    return tag


def scene_seed(seed: int, episode: int) -> int:
    """The scene seed of ``episode`` in a dataset of ``seed``."""
    return seed * SEED_STRIDE + episode


def _write_json(path: Path, payload: dict) -> None:
    """Atomically, through a temporary file of this process (readers of the same dataset may run beside it)."""
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_text(json.dumps(payload, indent=2))
    os.replace(tmp, path)


@functools.cache  # meta.json is rewritten after every episode; the installed versions do not change
def _versions() -> dict[str, str | None]:
    out = {}
    for name in ("physiflow", "torch", "torchrl", "tensordict", "mujoco", "dm-control"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def _episode(config: VLADatasetConfig, index: int, tracker=None) -> tuple[TensorDict, dict]:
    task = config.tasks[index % len(config.tasks)]
    seed = scene_seed(config.seed, index)
    rng = np.random.RandomState(seed)
    with_images = rng.rand() >= config.language_only_fraction
    env = make_dm_env("scene", seed=seed, scene_task=task, from_pixels=with_images, extra_time=config.extra_time,
                      mode="physics" if tracker is not None else "kinematic", image_size=config.image_size,
                      ego_pitch_deg=config.ego_pitch_deg, ego_fovy_deg=config.ego_fovy_deg,
                      path_wander_deg=config.path_wander_deg)
    timestep = env.reset()
    images, samples = [], []
    while not timestep.last():
        if env.task.step_index % config.record_every == 0:
            samples.append(env.task.step_index)
            if with_images:
                images.append((timestep.observation["pixels/ego"], timestep.observation["pixels/exo"]))
        action = timestep.observation["reference/future"][0] if tracker is None else tracker(timestep.observation)
        timestep = env.step(action)
    qpos = env.task.trajectory  # what the robot did, 50 Hz
    executed = MotionClip(1 / env.task.config.control_dt, qpos[:, :3], qpos[:, 3:7], qpos[:, 7:])
    windows, valid = executed.future_windows(config.horizon, frame="heading")
    frames = np.array(samples)
    size = config.image_size
    ego = np.stack([e for e, _ in images]) if with_images else np.zeros((len(frames), size, size, 3), np.uint8)
    exo = np.stack([x for _, x in images]) if with_images else np.zeros((len(frames), size, size, 3), np.uint8)
    n = len(frames)
    goal = task_goal(task, env.task.motion.metadata)
    goal_heading = (goal_in_heading_frame(goal, executed.root_pos[frames], executed.heading[frames])
                    if goal is not None else np.zeros((n, 2)))
    data = TensorDict({
        "pixels": {"ego": torch.from_numpy(ego), "exo": torch.from_numpy(exo)},
        "state": torch.as_tensor(executed.state[frames], dtype=torch.float32),
        "state_heading": torch.as_tensor(executed.state_heading[frames], dtype=torch.float32),
        "motion": torch.as_tensor(windows[frames], dtype=torch.float32),
        "motion_mask": torch.as_tensor(valid[frames]),
        "task_id": torch.full((n,), task_id(task)), "episode": torch.full((n,), index),
        "has_images": torch.full((n,), with_images), "frame": torch.as_tensor(frames),
        "goal": torch.as_tensor(goal_heading, dtype=torch.float32), "goal_valid": torch.full((n,), goal is not None),
    }, batch_size=[n])  # fmt: skip
    meta = {"episode": index, "task": task, "instruction": env.task.motion.instruction, "scene_seed": seed,
            "scene": env.task.layout.scene, "has_images": bool(with_images), "samples": n,
            "success": bool(env.task.evaluate()["success"]), "metadata": env.task.motion.metadata}
    return data, meta


def _write_episode(root: Path, config: VLADatasetConfig, index: int, tracker=None) -> dict:
    """Generate episode ``index`` into ``root/episodes`` (a hidden partial folder renamed when complete)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    data, meta = _episode(config, index, tracker)
    final = root / "episodes" / f"{index:06d}"
    partial = root / "episodes" / f".{index:06d}.partial"
    shutil.rmtree(partial, ignore_errors=True)
    data.memmap(partial)
    os.replace(partial, final)  # the episode appears only once complete
    return meta


def _episode_results(root: Path, config: VLADatasetConfig, todo: list[int], tracker, workers: int):
    """Metadata of each new episode as it completes (in a spawn process pool when ``workers > 1``)."""
    if workers <= 1:
        for i in todo:
            yield _write_episode(root, config, i, tracker)
        return
    if tracker is not None:
        raise ValueError("workers > 1 replays kinematically only (a tracker callable is not shared across processes)")
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(_write_episode, root, config, i) for i in todo]
        for future in as_completed(futures):
            yield future.result()


def generate_vla_dataset(root: str | Path, config: VLADatasetConfig | None = None, *, tracker=None,
                         progress: bool = True, workers: int = 1) -> VLADataset:
    """Generate (or resume) the dataset at ``root``; returns it. ``tracker(observation) -> joint targets``
    replays through physics; without one the replay is kinematic. ``workers > 1`` generates episodes in
    that many processes (kinematic replay); the index lists each episode once it is complete."""
    config = config or VLADatasetConfig()
    root = Path(root)
    (root / "episodes").mkdir(parents=True, exist_ok=True)
    index = _read_index(root) if (root / INDEX).is_file() else {"episodes": []}
    done = {e["episode"] for e in index["episodes"]}
    todo = [i for i in range(config.episodes) if i not in done]
    start, frames = time.perf_counter(), 0
    _write_meta(root, config, index, frames, 0.0, workers)  # readable from the start, and once interrupted
    results = _episode_results(root, config, todo, tracker, workers)
    for meta in tqdm(results, total=len(todo), desc="VLA episodes", disable=not progress):
        index["episodes"].append(meta)
        index["episodes"].sort(key=lambda e: e["episode"])
        _write_json(root / INDEX, index)
        frames += meta["samples"]
        _write_meta(root, config, index, frames, time.perf_counter() - start, workers)
    return VLADataset(root)


def _write_meta(root: Path, config: VLADatasetConfig, index: dict, frames: int, elapsed: float, workers: int) -> None:
    """``meta.json`` (atomic): the config, the counts of the episodes listed in ``index`` and this run's
    throughput so far (``frames`` new samples in ``elapsed`` s)."""
    tasks = [e["task"] for e in index["episodes"]]
    _write_json(root / META, {"config": asdict(config), "episodes": len(index["episodes"]),
                              "samples": sum(e["samples"] for e in index["episodes"]),
                              "language_only": sum(not e["has_images"] for e in index["episodes"]),
                              "task_mix": {t: tasks.count(t) for t in TASKS}, "versions": _versions(),
                              "last_run": {"new_samples": frames, "seconds": elapsed, "workers": workers,
                                           "samples_per_s": frames / elapsed if elapsed > 0 else None}})


def _read_index(root: Path) -> dict:
    """The dataset's episode index; a broken one raises a ``ValueError`` naming the file."""
    index = read_json(root / INDEX, what="the dataset's episode index")
    if not isinstance(index, dict) or not isinstance(index.get("episodes"), list):
        raise ValueError(f"{root / INDEX}: the dataset's episode index needs an 'episodes' list")
    return index


def _consolidated(root: Path, episodes: list[dict]) -> TensorDict:
    """The samples of ``episodes`` (index entries) in their order, memory-mapped from ``root/consolidated``,
    which is (re)written first when it does not hold exactly these episodes."""
    folder, stamp = root / CONSOLIDATED, [[e["episode"], e["samples"]] for e in episodes]
    listing = folder / "episodes.json"
    if listing.is_file() and json.loads(listing.read_text()) == stamp:
        return TensorDict.load_memmap(folder)
    parts = [TensorDict.load_memmap(root / "episodes" / f"{e['episode']:06d}") for e in episodes]
    partial = root / f".{CONSOLIDATED}.{os.getpid()}.partial"
    shutil.rmtree(partial, ignore_errors=True)
    joined = parts[0][0].expand(sum(len(p) for p in parts)).memmap_like(partial)
    start = 0
    for part in parts:
        joined[start : start + len(part)] = part
        start += len(part)
    (partial / "episodes.json").write_text(json.dumps(stamp))
    shutil.rmtree(folder, ignore_errors=True)  # a stale join, of an earlier index
    os.replace(partial, folder)  # the join appears only once complete
    return TensorDict.load_memmap(folder)


class VLADataset:
    """Reader of a generated dataset: complete episodes only, memory-mapped."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        if not (self.root / INDEX).is_file():
            raise FileNotFoundError(f"no VLA dataset at {self.root} (missing {INDEX})")
        self.episodes = _read_index(self.root)["episodes"]
        self.data = _consolidated(self.root, self.episodes) if self.episodes else TensorDict({}, [0])
        by_episode = {e["episode"]: e["instruction"] for e in self.episodes}
        self.instructions = [by_episode[int(i)] for i in self.data["episode"]] if self.episodes else []

    def __len__(self) -> int:
        return self.data.shape[0]

    @property
    def meta(self) -> dict:
        return read_json(self.root / META, what="the dataset's summary")

    @property
    def scene_views(self) -> dict:
        """The scene settings its views were rendered with: ``image_size``, ``ego_pitch_deg``, ``ego_fovy_deg``
        (``None``: the G1 MJCF's ego mount, which datasets written before these fields used)."""
        config = self.meta["config"]
        return {"image_size": config["image_size"], "ego_pitch_deg": config.get("ego_pitch_deg"),
                "ego_fovy_deg": config.get("ego_fovy_deg")}

    def episode_rows(self, episode: int) -> torch.Tensor:
        """Indices into :attr:`data` of ``episode``'s samples, in time order."""
        rows = torch.nonzero(self.data["episode"] == episode).reshape(-1)
        if len(rows) == 0:
            raise ValueError(f"episode {episode} is not in the dataset at {self.root}")
        return rows[self.data["frame"][rows].argsort()]

    def odometry(self) -> torch.Tensor:
        """``[N, 4]``: each sample's :func:`~physiflow.modules.chunking.odometry` since its episode's first sample
        (the episode's start, where the instruction was given), in :attr:`data`'s order."""
        out = torch.zeros(len(self), ODOMETRY_DIM)
        dt = ControlConfig().control_dt
        for e in self.episodes:
            rows = self.episode_rows(e["episode"])
            frames = self.data["frame"][rows]
            if frames[0] != 0:
                raise ValueError(f"episode {e['episode']} of {self.root} has no sample at its start (frame 0)")
            out[rows] = odometry(self.data["state"][rows].double(), frames.double() * dt).float()
        return out

    def oracle(self, *, at_start: bool = False) -> torch.Tensor:
        """``[N, ORACLE_DIM]``: what a perfect intent holds at each sample (:func:`~physiflow.motion.tasks.task_oracle`
        of its episode's task and metadata at the sample's pose), in :attr:`data`'s order; with ``at_start``, at
        its episode's first sample (the goal where the instruction was given)."""
        out = torch.zeros(len(self), ORACLE_DIM)
        for e in self.episodes:
            rows = self.episode_rows(e["episode"])
            s = unpack_state(self.data["state"][rows[:1] if at_start else rows].double())
            features = task_oracle(e["task"], e["metadata"], s.root_pos.numpy(), quat_yaw(s.root_quat).numpy())
            out[rows] = torch.as_tensor(features, dtype=torch.float32)
        return out

    def ego_goal_pixels(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Where the object each sample's instruction names lies in its ego image: ``(uv [N, 2], valid [N])`` in
        :attr:`data`'s order (image coordinates in [-1, 1], :func:`~physiflow.envs.scene_layout.ego_image_points`,
        from the sample's pose and the dataset's ego camera); ``valid`` where the sample has views, its task names
        an object and the object is in the image (occlusion not considered)."""
        model = load_g1_model()
        views = self.scene_views
        set_camera(model, EGO_CAMERA, pitch_deg=views["ego_pitch_deg"], fovy_deg=views["ego_fovy_deg"])
        uv, valid = torch.zeros(len(self), 2), torch.zeros(len(self), dtype=torch.bool)
        for e in self.episodes:
            point = goal_object_point(e["metadata"])
            if point is None or not e["has_images"]:
                continue
            rows = self.episode_rows(e["episode"])
            s = unpack_state(self.data["state"][rows].double())
            qpos = torch.cat([s.root_pos, s.root_quat, s.joint_pos], dim=-1).numpy()
            pixels, inside = ego_image_points(model, qpos, np.repeat(point[None], len(rows), axis=0))
            uv[rows] = torch.as_tensor(np.where(inside[:, None], pixels, 0.0), dtype=torch.float32)
            valid[rows] = torch.as_tensor(inside)
        return uv, valid

    def previous_frames(self, count: int = 1) -> torch.Tensor:
        """``[N, count, 38]``: the ``count`` frames of the executed 50 Hz motion before each sample's state, in
        the heading frame of that state, as ``motion`` is (:func:`~physiflow.modules.chunking.frames_before`).
        A motion-context generator's ``previous`` input (:attr:`MotionGeneratorConfig.context_frames`)."""
        out = torch.zeros(len(self), count, self.data["state"].shape[-1])
        for e in self.episodes:
            rows = self.episode_rows(e["episode"])
            out[rows] = frames_before(self._episode_states(e["episode"]), self.data["frame"][rows], count)
        return out

    def future_frames(self, count: int, *, stride: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
        """``(motion [N, count, 38], mask [N, count])``: the executed 50 Hz motion's frames ``stride, 2 * stride,
        ..., count * stride`` after each sample's state, in its heading frame as ``motion`` is, and whether each
        lies inside the episode (:func:`~physiflow.modules.chunking.frames_after`; ``stride = 1`` and
        ``count = horizon``: ``motion`` and ``motion_mask`` themselves). A strided generator's targets
        (:attr:`~physiflow.modules.flow.MotionGeneratorConfig.frame_stride`)."""
        out = torch.zeros(len(self), count, self.data["state"].shape[-1])
        valid = torch.zeros(len(self), count, dtype=torch.bool)
        for e in self.episodes:
            rows = self.episode_rows(e["episode"])
            out[rows], valid[rows] = frames_after(self._episode_states(e["episode"]), self.data["frame"][rows], count,
                                                  stride=stride)
        return out, valid

    def motion_tokens(self, stride: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
        """A generator's targets ``(motion [N, H, 38], mask [N, H])`` for its ``frame_stride`` (H the dataset's
        horizon): the recorded ``motion`` and ``motion_mask`` at stride 1, else :meth:`future_frames`."""
        if stride == 1:
            return self.data["motion"].clone(), self.data["motion_mask"].clone()
        return self.future_frames(self.data["motion"].shape[1], stride=stride)

    def episode_motion(self, episode: int) -> MotionClip:
        """The 50 Hz motion the episode executed, rebuilt from its samples' world states and future windows
        (every frame lies in a sample's window while ``record_every <= horizon``)."""
        s = unpack_state(self._episode_states(episode).double())
        return MotionClip(1 / ControlConfig().control_dt, s.root_pos.numpy(), s.root_quat.numpy(),
                          s.joint_pos.numpy())

    def _episode_states(self, episode: int) -> torch.Tensor:
        """The episode's executed world states ``[T, 38]`` at 50 Hz (see :meth:`episode_motion`)."""
        rows = self.episode_rows(episode)
        states, frames = self.data["state"][rows], self.data["frame"][rows].tolist()
        windows, valid = heading_to_world(self.data["motion"][rows], states), self.data["motion_mask"][rows]
        length = frames[-1] + 1 + int(valid[-1].sum())
        out, filled = torch.zeros(length, states.shape[-1]), torch.zeros(length, dtype=torch.bool)
        for i, frame in enumerate(frames):
            out[frame], filled[frame] = states[i], True
            k = int(valid[i].sum())
            out[frame + 1 : frame + 1 + k], filled[frame + 1 : frame + 1 + k] = windows[i, :k], True
        if not filled.all():
            raise ValueError(f"episode {episode} of {self.root}: frames {(~filled).nonzero().reshape(-1).tolist()[:5]}"
                             " lie in no sample's window (record_every > horizon)")
        return out
