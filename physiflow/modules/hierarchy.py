"""``HierarchicalPolicy``: the three brains composed at their rates, with all bookkeeping in the TensorDict.

Every 50 Hz control step the policy reads the environment's observation and its own recurrent state (under
``"hierarchy"``) and writes the action and the next recurrent state (under ``("next", "hierarchy")``, the
torchrl recurrent idiom; :meth:`HierarchicalPolicy.make_tensordict_primer` gives the ``TensorDictPrimer`` that creates
and resets it, :func:`hierarchical_env` wraps an environment with it and ``InitTracker``). Per env, whenever
the current chunk's ``execute`` frames are used up (and at every episode start, ``is_init``):

1. the **intent** (the paper's "Neocortical brain", 10 Hz) maps the views and the instruction to ``z_vl``;
2. the **planner** ("Basal ganglionic brain", 10 Hz in) maps ``z_vl`` and the state to a chunk of ``H``
   50 Hz frames, placed in the world at the anchor state (the robot's measured state by default);

and every step the chunk executor hands out the next frame, and the **controller** ("Cerebellar brain",
50 Hz; the environment's PD servos run at 1 kHz) turns it into the action. Each brain can be swapped:

* intents: :class:`CVAEIntent` (an ``IntentCVAE`` prior), :class:`TaskIntent` (one fixed code per task id);
* planners: :class:`GeneratorPlanner` (flow matching, DDPM, AR), :class:`ReferencePlanner` (the
  environment's ground-truth motion), or ``None`` (no motion plan: the LeVERB-style baseline);
* controllers: :class:`TrackerController` (the student tracker, closed loop), :class:`OpenLoopController`
  (the frame's joints straight to the PD servos), :class:`KinematicController` (the 38-d frame itself, for
  the scene's kinematic mode), :class:`LatentVerbController` (``z_vl`` + proprioception -> targets).

Recurrent state per env: ``step [1]`` (control steps since reset), ``cursor [1]`` (frames of the chunk
executed), ``z_vl [D]``, ``chunk [H, 38]`` (world frame), ``previous_reference``/``reference [38]`` (the
reference frames of the last two steps) and ``action_history [history, 29]`` (the controller's raw outputs,
newest first: the tracker's residual actions, which its proprioception expects in place of the
environment's absolute targets).
"""

from __future__ import annotations

import time
from collections import defaultdict
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.data import Composite, Unbounded
from torchrl.envs import Compose, InitTracker, TensorDictPrimer, TransformedEnv

from physiflow.envs.tracking import reference_features, state_anchor_error
from physiflow.modules.chunking import fuse_chunks, heading_to_world, world_to_frame, world_to_heading_state
from physiflow.robot.conventions import STATE_DIM
from physiflow.robot.kinematics import TorchForwardKinematics

STATE = "hierarchy"
NUM_JOINTS = 29
PROPRIO_FRAME = 93  # gyro 3, gravity 3, joint positions 29, joint velocities 29, last action 29


@dataclass(frozen=True)
class HierarchyConfig:
    """Rates and sizes of the hierarchy."""

    execute: int = 5  # control steps per plan (5 at 50 Hz = plans at 10 Hz)
    horizon: int = 10  # frames per chunk
    latent_dim: int = 256
    fuse: float = 0.0  # overlap fusion of consecutive chunks (0 = off), see fuse_chunks
    condition_on: str = "robot"  # plan from the robot's measured state, or "reference" (the last frame)
    history: int = 5  # proprioception frames in the observation
    state_key: tuple[str, ...] = ("observation", "state")
    state_root: str = STATE  # where the recurrent state lives (two hierarchies in one TensorDict need two)

    def __post_init__(self):
        if self.condition_on not in ("robot", "reference"):
            raise ValueError(f"condition_on must be 'robot' or 'reference', got {self.condition_on!r}")
        if not 1 <= self.execute <= self.horizon - 1:
            raise ValueError(f"execute must be in [1, horizon - 1] = [1, {self.horizon - 1}], got {self.execute}")


# ----------------------------------------------------------------------------------------------- intents
class CVAEIntent(nn.Module):
    """``z_vl`` from an :class:`~physiflow.modules.intent.IntentPrior` on the two views and the instruction."""

    def __init__(self, prior: nn.Module, *, ego_key=("pixels", "ego"), exo_key=("pixels", "exo"),
                 text_key="instruction"):
        super().__init__()
        self.prior, self.keys = prior, (ego_key, exo_key, text_key)

    def forward(self, td: TensorDictBase) -> torch.Tensor:
        for key in self.keys:
            if key not in td.keys(True):
                raise KeyError(f"CVAEIntent needs key {key!r} (an environment with pixels and instructions)")
        return self.prior(td.get(self.keys[0]), td.get(self.keys[1]), td.get(self.keys[2]))


class TaskIntent(nn.Module):
    """A fixed code per task: ``latents [num_tasks, D]`` indexed by ``td[task_key]`` (an oracle stand-in)."""

    def __init__(self, latents: torch.Tensor, *, task_key="task_id"):
        super().__init__()
        self.register_buffer("latents", latents.float())
        self.task_key = task_key

    def forward(self, td: TensorDictBase) -> torch.Tensor:
        return self.latents[td.get(self.task_key).reshape(-1).long()]


# ----------------------------------------------------------------------------------------------- planners
class GeneratorPlanner(nn.Module):
    """A motion generator ``generator(z_vl, state_heading) -> chunk [B, H, 38]`` (heading frame), in the world."""

    def __init__(self, generator: nn.Module):
        super().__init__()
        self.generator = generator

    def forward(self, td: TensorDictBase, z: torch.Tensor, anchor: torch.Tensor) -> torch.Tensor:
        return heading_to_world(self.generator(z, world_to_heading_state(anchor)), anchor)


class ReferencePlanner(nn.Module):
    """The environment's own motion: ``td[key]`` ``[B, H, 38]`` world frames (``("reference", "future")``)."""

    def __init__(self, *, key=("reference", "future")):
        super().__init__()
        self.key = key

    def forward(self, td: TensorDictBase, z: torch.Tensor, anchor: torch.Tensor) -> torch.Tensor:
        return td.get(self.key)


# ----------------------------------------------------------------------------------------------- controllers
@dataclass
class ControlInput:
    """What a controller sees at one step (``B`` envs)."""

    td: TensorDictBase  # the environment's observation
    robot: torch.Tensor  # [B, 38] measured state (world)
    previous: torch.Tensor  # [B, 38] reference frame of the previous step (world)
    current: torch.Tensor  # [B, 38] reference frame of this step
    target: torch.Tensor  # [B, 38] reference frame of the next step (what the action aims at)
    z: torch.Tensor  # [B, D]
    action_history: torch.Tensor  # [B, history, 29] raw controller outputs, newest first


class TrackerController(nn.Module):
    """The student tracker in closed loop: ``target joints + action_scale * head(observation)``.

    The observation is the tracking task's student vector: the proprioception history with its last-action
    slots holding the tracker's own residual actions, the 41-d features of the current reference frame
    (:func:`~physiflow.losses.physics.reference_features`, in the robot's heading frame) and, for a tracker
    trained with it, the anchor error (:func:`~physiflow.envs.tracking.anchor_error`: the reference's torso
    relative to the robot's, both from forward kinematics of the 38-d states). ``action_scale``,
    ``control_dt`` and the anchor mode are the tracker's own (:meth:`TrackerConfig.tracking_contract`).
    """

    def __init__(self, tracker, *, proprio_key=("observation", "proprio")):
        super().__init__()
        contract = tracker.config.tracking_contract()
        self.head, self.proprio_key = tracker.student_head, proprio_key
        self.action_scale, self.dt = contract["action_scale"], contract["control_dt"]
        self.anchor_mode = contract["anchor_observation"]
        self.kinematics = TorchForwardKinematics() if self.anchor_mode != "none" else None

    def observation(self, inp: ControlInput) -> torch.Tensor:
        proprio = inp.td.get(self.proprio_key)
        frames = proprio.view(proprio.shape[0], -1, PROPRIO_FRAME).clone()
        frames[..., -NUM_JOINTS:] = inp.action_history[:, : frames.shape[1]]
        refs = world_to_frame(torch.stack([inp.previous, inp.current], dim=1), inp.robot)
        features = reference_features(refs[:, 0], refs[:, 1:], dt=self.dt)[:, 0]
        parts = [frames.flatten(1), features]
        if self.kinematics is not None:
            anchor = state_anchor_error(inp.robot, inp.current, self.anchor_mode, self.kinematics)
            parts.append(anchor.to(features.dtype))
        return torch.cat(parts, dim=-1)

    def forward(self, inp: ControlInput) -> tuple[torch.Tensor, torch.Tensor]:
        raw = self.head(self.observation(inp))
        raw = raw[0] if isinstance(raw, tuple) else raw
        return inp.target[:, 9:] + self.action_scale * raw, raw


class OpenLoopController(nn.Module):
    """The target frame's joints straight to the PD servos (the paper's open-loop real-robot setting)."""

    def forward(self, inp: ControlInput) -> tuple[torch.Tensor, torch.Tensor]:
        return inp.target[:, 9:], torch.zeros_like(inp.target[:, 9:])


class KinematicController(nn.Module):
    """The target frame itself (38-d), for the scene's kinematic mode (playback, no dynamics)."""

    def forward(self, inp: ControlInput) -> tuple[torch.Tensor, torch.Tensor]:
        return inp.target, torch.zeros_like(inp.target[:, 9:])


class LatentVerbController(nn.Module):
    """LeVERB-style low level: ``net(cat(z_vl, proprioception)) -> 29 absolute joint targets``."""

    def __init__(self, net: nn.Module, *, proprio_key=("observation", "proprio")):
        super().__init__()
        self.net, self.proprio_key = net, proprio_key

    def forward(self, inp: ControlInput) -> tuple[torch.Tensor, torch.Tensor]:
        action = self.net(torch.cat([inp.z, inp.td.get(self.proprio_key)], dim=-1))
        return action, torch.zeros_like(action)


# ----------------------------------------------------------------------------------------------- the policy
def state_primer(config: HierarchyConfig) -> TensorDictPrimer:
    """The ``TensorDictPrimer`` that creates (zeros) and resets a hierarchy's recurrent state."""
    return TensorDictPrimer(recurrent_state_spec(config), expand_specs=True)


def recurrent_state_spec(config: HierarchyConfig) -> Composite:
    """Per-env shapes of the hierarchy's recurrent state (no batch dimensions)."""
    c = config
    return Composite({c.state_root: Composite(
        step=Unbounded((1,), dtype=torch.int64), cursor=Unbounded((1,), dtype=torch.int64),
        z_vl=Unbounded((c.latent_dim,)), chunk=Unbounded((c.horizon, STATE_DIM)),
        previous_reference=Unbounded((STATE_DIM,)), reference=Unbounded((STATE_DIM,)),
        action_history=Unbounded((c.history, NUM_JOINTS)),
    )})  # fmt: skip


class HierarchicalPolicy(TensorDictModuleBase):
    """The multi-rate policy; see the module docstring.

    Args (keyword-only):
        intent: ``intent(td) -> z_vl [b, D]`` on the envs that plan this step.
        planner: ``planner(td, z_vl, anchor_world) -> chunk_world [b, H, 38]``, or ``None``.
        controller: ``controller(ControlInput) -> (action [B, A], raw [B, 29])``.
        config: :class:`HierarchyConfig`.
        action_key: where the action is written.
        profile: accumulate wall-clock seconds per brain in :attr:`timings` (for benchmarks).
    """

    def __init__(self, *, intent: nn.Module, planner: nn.Module | None, controller: nn.Module,
                 config: HierarchyConfig | None = None, action_key="action", profile: bool = False):
        super().__init__()
        self.intent, self.planner, self.controller = intent, planner, controller
        self.config = config or HierarchyConfig()
        self.action_key, self.profile = action_key, profile
        self.timings: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        names = ("step", "cursor", "z_vl", "chunk", "previous_reference", "reference", "action_history")
        self.state_keys = [(self.config.state_root, n) for n in names]
        self.in_keys = [self.config.state_key, "is_init", *self.state_keys]
        self.out_keys = [action_key, *[("next", *k) for k in self.state_keys]]

    def state_spec(self) -> Composite:
        """Per-env shapes of the recurrent state (no batch dimensions)."""
        return recurrent_state_spec(self.config)

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """Creates the recurrent state at reset (zeros; the policy initialises it where ``is_init``); the name
        torchrl's ``get_primers_from_module`` looks for."""
        return state_primer(self.config)

    def _timed(self, name: str, fn, *args):
        if not self.profile:
            return fn(*args)
        start = time.perf_counter()
        out = fn(*args)
        self.timings[name] += time.perf_counter() - start
        self.calls[name] += 1
        return out

    def _read_state(self, td: TensorDictBase, robot: torch.Tensor) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """The recurrent state (cloned) and the envs that start an episode (``is_init`` or no state yet)."""
        batch = robot.shape[0]
        if self.state_keys[0] not in td.keys(True):
            td.update(self.state_spec().zero().expand(*td.batch_size).to(robot.device).clone())
            init = torch.ones(batch, dtype=torch.bool, device=robot.device)
        else:
            init = td.get("is_init", torch.zeros(batch, 1, dtype=torch.bool, device=robot.device)).reshape(-1)
        state = {k[1]: td.get(k).reshape(batch, *td.get(k).shape[td.batch_dims:]).clone() for k in self.state_keys}
        if init.any():
            for name in ("step", "action_history", "z_vl"):
                state[name][init] = 0
            state["cursor"][init] = self.config.execute  # plan now
            state["previous_reference"][init] = robot[init]
            state["reference"][init] = robot[init]
            state["chunk"][init] = robot[init, None].expand(-1, self.config.horizon, -1)
        return state, init

    def _plan(self, flat: TensorDictBase, state: dict[str, torch.Tensor], robot: torch.Tensor) -> None:
        """Intent and planner on the envs whose chunk is used up (``flat``: the observation, flattened)."""
        rows = (state["cursor"].reshape(-1) >= self.config.execute).nonzero().reshape(-1)
        if len(rows) == 0:
            return
        sub = flat[rows]
        z = self._timed("intent", self.intent, sub)
        state["z_vl"][rows] = z.to(state["z_vl"].dtype)
        if self.planner is not None:
            anchor = robot[rows] if self.config.condition_on == "robot" else state["reference"][rows]
            chunk = self._timed("planner", self.planner, sub, z, anchor)
            leftover = state["chunk"][rows, self.config.execute :]
            started = state["step"][rows, 0] == 0
            fused = fuse_chunks(leftover, chunk, self.config.fuse)
            state["chunk"][rows] = torch.where(started[:, None, None], chunk, fused)
        state["cursor"][rows] = 0

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch_shape = tensordict.batch_size
        robot = tensordict.get(self.config.state_key).reshape(-1, STATE_DIM)
        with torch.no_grad():
            state, _ = self._read_state(tensordict, robot)
            flat = tensordict.reshape(-1)
            self._plan(flat, state, robot)
            index = torch.arange(robot.shape[0], device=robot.device)
            target = state["chunk"][index, state["cursor"].reshape(-1)]
            inp = ControlInput(td=flat, robot=robot, previous=state["previous_reference"],
                               current=state["reference"], target=target, z=state["z_vl"],
                               action_history=state["action_history"])
            action, raw = self._timed("controller", self.controller, inp)
        nxt = {"step": state["step"] + 1, "cursor": state["cursor"] + 1, "z_vl": state["z_vl"],
               "chunk": state["chunk"], "previous_reference": state["reference"], "reference": target,
               "action_history": torch.cat([raw[:, None], state["action_history"][:, :-1]], dim=1)}
        tensordict.set(self.action_key, action.reshape(*batch_shape, -1))
        for key in self.state_keys:
            value = nxt[key[1]]
            tensordict.set(("next", *key), value.reshape(*batch_shape, *value.shape[1:]))
        return tensordict

    def latency_ms(self) -> dict[str, float]:
        """Mean milliseconds per call of each brain since profiling began."""
        return {k: 1e3 * self.timings[k] / max(self.calls[k], 1) for k in self.timings}


def hierarchical_env(env, *configs: HierarchyConfig | HierarchicalPolicy) -> TransformedEnv:
    """``env`` with ``InitTracker`` and the recurrent-state primers of one or more hierarchies (their configs
    or the policies; none = the default config)."""
    configs = [c.config if isinstance(c, HierarchicalPolicy) else c for c in configs] or [HierarchyConfig()]
    primers = [state_primer(c) for c in configs]
    return TransformedEnv(env, Compose(InitTracker(), *primers))
