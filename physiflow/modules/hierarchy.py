"""``HierarchicalPolicy``: the three brains composed at their rates, with all bookkeeping in the TensorDict.

Every 50 Hz control step the policy reads the environment's observation and its own recurrent state (under
``"hierarchy"``) and writes the action and the next recurrent state (under ``("next", "hierarchy")``, the
torchrl recurrent idiom; :meth:`HierarchicalPolicy.make_tensordict_primer` gives the ``TensorDictPrimer`` that creates
and resets it, :func:`hierarchical_env` wraps an environment with it and ``InitTracker``). Per env, whenever
the current chunk's ``execute`` frames are used up (and at every episode start, ``is_init``):

1. the **intent** (the paper's "Neocortical brain", 10 Hz) maps the views and the instruction to ``z_vl``;
2. the **planner** ("Basal ganglionic brain", 10 Hz in) maps ``z_vl`` and the state to a chunk of ``H``
   50 Hz frames, placed in the world at the anchor state (the robot's measured state by default);

and every step the policy hands out the chunk's next frame, and the **controller** ("Cerebellar brain",
50 Hz; the environment's PD servos run at 1 kHz) turns it into the action. Each brain is a
``TensorDictModuleBase`` with declared keys (see :class:`HierarchicalPolicy`) and can be swapped:

* intents (``-> "z_vl"``): ``IntentCVAE.inference_module`` (the CVAE prior on the views and the instruction),
  :class:`TaskIntent` (one fixed code per task id);
* planners: :class:`GeneratorPlanner` (flow matching, DDPM, AR), :class:`ReferencePlanner` (the
  environment's ground-truth motion), or ``None`` (no motion plan: the LeVERB-style baseline);
* controllers: :class:`TrackerController` (the student tracker, closed loop), :class:`OpenLoopController`
  (the frame's joints straight to the PD servos), :class:`KinematicController` (the 38-d frame itself, for
  the scene's kinematic mode), :class:`LatentVerbController` (``z_vl`` + proprioception -> targets).

Recurrent state per env: ``step [1]`` (control steps since reset), ``cursor [1]`` (frames of the chunk
executed), ``z_vl [D]``, ``chunk [H, 38]`` (world frame), ``previous_reference``/``reference [38]`` (the
reference frames of the last two steps), ``action_history [history, 29]`` (the controller's raw outputs,
newest first: the tracker's residual actions, which its proprioception expects in place of the
environment's absolute targets) and, for an intent that keeps one (``HierarchyConfig.memory_dim > 0``),
``intent_memory [memory_dim]``: what it wrote under :data:`INTENT_MEMORY` at its last plan, handed back at the
next (zeros at an episode's start). With ``HierarchyConfig.odometry="anchor"`` also ``origin [38]`` (the state
at the episode's start) and ``turned [1]`` (the anchor's heading change since, unwrapped): the intent then reads the
planning anchor's odometry (:data:`ODOMETRY_SOURCES`) in place of the environment's.
"""

from __future__ import annotations

import time
from collections import defaultdict
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.data import Composite, Unbounded
from torchrl.envs import Compose, InitTracker, TensorDictPrimer, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from physiflow.envs.config import PROPRIO_DIM
from physiflow.envs.tracking import reference_features, state_anchor_error
from physiflow.modules.chunking import (
    fuse_chunks,
    heading_to_world,
    odometry_step,
    world_to_frame,
    world_to_heading_state,
)
from physiflow.robot.conventions import (
    NUM_JOINTS,
    STATE_DIM,
    matrix_to_rot6d,
    matrix_yaw,
    rot6d_to_matrix,
    yaw_to_matrix,
)
from physiflow.robot.kinematics import TorchForwardKinematics

STATE = "hierarchy"


PLANNING_ANCHORS = ("robot", "reference", "reanchored", "leashed")
"""Where a new chunk is planned from (:func:`planning_anchor`)."""

PLANNING_LEASH_M = 0.15
"""How far (m) the ``"leashed"`` planning anchor may lead the robot in the plane by default
(``HierarchyConfig.planning_leash_m``, :func:`planning_anchor`)."""


def planning_anchor(rule: str, robot: torch.Tensor, reference: torch.Tensor, *,
                    leash_m: float = PLANNING_LEASH_M) -> torch.Tensor:
    """The world state ``[B, 38]`` a new chunk starts from, by ``rule``: ``"robot"``: the measured state
    ``robot [B, 38]``; ``"reference"``: the last reference frame ``reference [B, 38]``; ``"reanchored"``: the
    reference's own pose (joints, height, tilt) re-placed at the robot's measured xy and yaw, so that drift
    is corrected while the tracker's joint error is not fed back into the plan; ``"leashed"``: the reference,
    moved in the plane toward the robot only as far as it leads it by more than ``leash_m`` (m), so that a plan
    goes no further ahead of a lagging tracker than that while a tracker that keeps up is not held back."""
    if rule == "robot":
        return robot
    if rule == "reference":
        return reference
    if rule == "leashed":
        lead = reference[:, :2] - robot[:, :2]
        distance = torch.linalg.vector_norm(lead, dim=-1, keepdim=True)
        scale = torch.clamp(leash_m / distance.clamp_min(1e-9), max=1.0)
        return torch.cat([robot[:, :2] + lead * scale, reference[:, 2:]], dim=-1)
    if rule != "reanchored":
        raise ValueError(f"unknown planning anchor {rule!r}; known: {list(PLANNING_ANCHORS)}")
    rotation = rot6d_to_matrix(reference[:, 3:9])
    rz = yaw_to_matrix(matrix_yaw(rot6d_to_matrix(robot[:, 3:9])) - matrix_yaw(rotation))
    return torch.cat([robot[:, :2], reference[:, 2:3], matrix_to_rot6d(rz @ rotation), reference[:, 9:]], dim=-1)


def anchor_previous(previous: torch.Tensor, reference: torch.Tensor, anchor: torch.Tensor) -> torch.Tensor:
    """The reference frame before ``reference [B, 38]`` (``previous [B, 38]``, world) moved with it onto the
    planning ``anchor [B, 38]``: what a motion-context planner reads as the frame before its anchor (the
    previous frame itself when the anchor is the reference)."""
    return heading_to_world(world_to_frame(previous[:, None], reference), anchor)[:, 0]


ODOMETRY_SOURCES = ("robot", "anchor")
"""Whose progress since the episode's start the intent reads as its odometry (``HierarchyConfig.odometry``):
``"robot"``: the environment's, of the measured robot; ``"anchor"``: the planning anchor's
(:func:`~physiflow.modules.chunking.odometry_step` of the state each chunk is planned from), so that what the
intent reads of its progress is the progress of the motion the planner plans, which the tracker follows with a lag."""


@dataclass(frozen=True)
class HierarchyConfig:
    """Rates and sizes of the hierarchy."""

    execute: int = 5  # control steps per plan (5 at 50 Hz = plans at 10 Hz)
    horizon: int = 10  # frames per chunk
    latent_dim: int = 256
    fuse: float = 0.0  # overlap fusion of consecutive chunks (0 = off), see fuse_chunks
    # the planning anchor, one of PLANNING_ANCHORS (see planning_anchor): "reference" keeps the plan a world-frame
    # motion that an anchor-tracking tracker pulls the robot back onto, as it does the ground-truth motion
    condition_on: str = "reference"
    planning_leash_m: float = PLANNING_LEASH_M  # how far (m) the "leashed" anchor may lead the robot in the plane
    history: int = 5  # proprioception frames in the observation
    state_key: tuple[str, ...] = ("observation", "state")
    state_root: str = STATE  # where the recurrent state lives (two hierarchies in one TensorDict need two)
    memory_dim: int = 0  # what the intent keeps from one plan to the next (INTENT_MEMORY; 0: an intent without)
    odometry: str = "robot"  # one of ODOMETRY_SOURCES: whose progress the intent reads at odometry_key
    # whose odometry places what the robot's views see (SIGHTING_ODOMETRY): "robot" (the measured robot, whose camera
    # saw it) or None (the intent's odometry, as above)
    sighting_odometry: str | None = None
    odometry_key: tuple[str, ...] = ("observation", "odometry")  # the environment's (chunking.odometry) [4]

    def __post_init__(self):
        if self.odometry not in ODOMETRY_SOURCES:
            raise ValueError(f"odometry must be one of {list(ODOMETRY_SOURCES)} (the odometry sources), got "
                             f"{self.odometry!r}")
        if self.sighting_odometry not in (None, "robot"):
            raise ValueError(f"sighting_odometry must be None (the intent's odometry) or 'robot', got "
                             f"{self.sighting_odometry!r}")
        if self.condition_on not in PLANNING_ANCHORS:
            raise ValueError(f"condition_on must be one of {list(PLANNING_ANCHORS)} (the planning anchors), got "
                             f"{self.condition_on!r}")
        if not self.planning_leash_m > 0:
            raise ValueError(f"planning_leash_m must be > 0 (m), got {self.planning_leash_m}")
        if not 1 <= self.execute <= self.horizon - 1:
            raise ValueError(f"execute must be in [1, horizon - 1] = [1, {self.horizon - 1}], got {self.execute}")
        if self.memory_dim < 0:
            raise ValueError(f"memory_dim must be >= 0, got {self.memory_dim}")


# ----------------------------------------------------------------------------------------------- brain keys
# What the hierarchy writes for its brains beside the environment's observation (one home for the names):
Z_VL = "z_vl"  # [b, D] the intent's output, the planner's and LeVERB controller's input
PLAN = "plan"
ANCHOR = (PLAN, "anchor")  # [b, 38] world state a new chunk starts from
ANCHOR_PREVIOUS = (PLAN, "anchor_previous")  # [b, 38] world frame before the anchor (anchor_previous)
CHUNK = (PLAN, "chunk")  # [b, H, 38] the planner's output, world frame
ROBOT = (PLAN, "robot")  # [B, 38] measured state (world)
PREVIOUS = (PLAN, "previous_reference")  # [B, 38] reference frame of the previous step (world)
CURRENT = (PLAN, "reference")  # [B, 38] reference frame of this step
TARGET = (PLAN, "target")  # [B, 38] reference frame of the next step (what the action aims at)
HISTORY = (PLAN, "action_history")  # [B, history, 29] raw controller outputs, newest first
RAW_ACTION = (PLAN, "raw_action")  # [B, 29] a controller's raw output (the tracker's residual), if it has one
ACTION = "action"  # [B, A] a controller's action
INTENT_MEMORY = (PLAN, "intent_memory")  # [b, memory_dim] what the intent kept at its last plan (in), to keep (out)
SIGHTING_ODOMETRY = (PLAN, "sighting_odometry")  # [b, 4] the measured robot's odometry, for an intent that reads the
# anchor's (odometry="anchor") and places what its views see by the robot's (sighting_odometry="robot")
HIERARCHY_KEYS = (Z_VL, ANCHOR, ANCHOR_PREVIOUS, CHUNK, ROBOT, PREVIOUS, CURRENT, TARGET, HISTORY, INTENT_MEMORY,
                  SIGHTING_ODOMETRY)


def _environment_keys(*brains: TensorDictModuleBase) -> list:
    """The brains' input keys that the environment provides (not written by the hierarchy), in order."""
    return list(dict.fromkeys(k for brain in brains for k in brain.in_keys
                              if k != Z_VL and not (isinstance(k, tuple) and k[0] == PLAN)))


# ----------------------------------------------------------------------------------------------- intents
class TaskIntent(TensorDictModuleBase):
    """A fixed code per task: ``latents [num_tasks, D]`` indexed by ``td[task_key]`` -> ``"z_vl"`` (an oracle
    stand-in). The CVAE's intent is :meth:`IntentCVAE.inference_module <physiflow.modules.intent.IntentCVAE.\
inference_module>` (views and instruction -> ``"z_vl"``)."""

    def __init__(self, latents: torch.Tensor, *, task_key="task_id"):
        super().__init__()
        self.register_buffer("latents", latents.float())
        self.in_keys, self.out_keys = [task_key], [Z_VL]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        return td.set(Z_VL, self.latents[td.get(self.in_keys[0]).reshape(-1).long()])


# ----------------------------------------------------------------------------------------------- planners
def _previous_in_anchor_frame(previous: torch.Tensor, anchor: torch.Tensor) -> torch.Tensor:
    """``previous [B, 38]`` (world) -> ``[B, 1, 38]`` in the heading frame of ``anchor [B, 38]``."""
    return world_to_frame(previous[:, None], anchor)


class GeneratorPlanner(TensorDictSequential):
    """A motion generator (flow matching, DDPM, AR; or any ``generate(z_vl, state_heading) -> chunk_heading``)
    as the planner: ``("z_vl", ("plan", "anchor")) -> ("plan", "chunk")``. The generator runs in the anchor's
    heading frame (its ``as_module``) and the chunk is placed in the world. A generator with motion context
    (``config.context_frames == 1``) also reads ``("plan", "anchor_previous")``, the frame before the anchor,
    in the same heading frame."""

    def __init__(self, generator):
        heading_anchor, heading_chunk = (PLAN, "anchor_heading"), (PLAN, "chunk_heading")
        heading_previous = (PLAN, "previous_heading")
        context = getattr(getattr(generator, "config", None), "context_frames", 0)
        keys = {"in_keys": (Z_VL, heading_anchor, heading_previous)[: 2 + bool(context)],
                "out_keys": (heading_chunk,)}
        generate = generator.as_module(**keys) if hasattr(generator, "as_module") else TensorDictModule(
            generator, in_keys=list(keys["in_keys"]), out_keys=list(keys["out_keys"]))
        previous = [TensorDictModule(_previous_in_anchor_frame, in_keys=[ANCHOR_PREVIOUS, ANCHOR],
                                     out_keys=[heading_previous])] if context else []
        super().__init__(
            TensorDictModule(world_to_heading_state, in_keys=[ANCHOR], out_keys=[heading_anchor]),
            *previous,
            generate,
            TensorDictModule(heading_to_world, in_keys=[heading_chunk, ANCHOR], out_keys=[CHUNK]),
        )


class ReferencePlanner(TensorDictModuleBase):
    """The environment's own motion as the plan: ``td[key]`` ``[B, H, 38]`` world frames
    (``("reference", "future")``) -> ``("plan", "chunk")``."""

    def __init__(self, *, key=("reference", "future")):
        super().__init__()
        self.in_keys, self.out_keys = [key], [CHUNK]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        return td.set(CHUNK, td.get(self.in_keys[0]))


# ----------------------------------------------------------------------------------------------- controllers
class TrackerController(TensorDictModuleBase):
    """The student tracker in closed loop: ``action = target joints + action_scale * clip(student(observation))``,
    the student's mean action (torchrl's deterministic interaction, :meth:`MotionTracker.deterministic_student`)
    clipped into the tracker's action range (:meth:`TrackerConfig.action_bound`), as the tracking env that
    trained it clips; the clipped action is what the last-action slots hold.

    ``action_scale`` is per joint (:meth:`TrackerConfig.joint_action_scale`). The env it drives must run the
    tracker's PD servos (``pd_gains``).

    The observation is the tracking task's student vector: the proprioception history with its last-action
    slots holding the tracker's own residual actions, the 41-d features of the current reference frame
    (:func:`~physiflow.envs.tracking.reference_features`, in the robot's heading frame) and, for a tracker
    trained with it, the anchor error (:func:`~physiflow.envs.tracking.anchor_error`: the reference's torso
    relative to the robot's, both from forward kinematics of the 38-d states). ``action_scale``,
    ``control_dt`` and the anchor mode are the tracker's own (:meth:`TrackerConfig.tracking_contract`).
    Writes ``"action"`` and the residual ``("plan", "raw_action")``.
    """

    def __init__(self, tracker, *, proprio_key=("observation", "proprio")):
        super().__init__()
        contract = tracker.config.tracking_contract()
        self.student = tracker.deterministic_student()
        self.student_key, self.proprio_key = tracker.student_key, proprio_key
        self.register_buffer("action_scale", tracker.config.joint_action_scale(), persistent=False)  # [29]
        self.register_buffer("action_bound", tracker.config.action_bound(), persistent=False)  # [29]
        self.dt = contract["control_dt"]
        self.anchor_mode = contract["anchor_observation"]
        self.kinematics = TorchForwardKinematics() if self.anchor_mode != "none" else None
        self.in_keys = [proprio_key, ROBOT, PREVIOUS, CURRENT, TARGET, HISTORY]
        self.out_keys = [ACTION, RAW_ACTION]

    def observation(self, td: TensorDictBase) -> torch.Tensor:
        """The student observation ``[B, student_dim]`` (see the class docstring)."""
        proprio, history, robot = td.get(self.proprio_key), td.get(HISTORY), td.get(ROBOT)
        frames = proprio.view(proprio.shape[0], -1, PROPRIO_DIM).clone()
        frames[..., -NUM_JOINTS:] = history[:, : frames.shape[1]]
        refs = world_to_frame(torch.stack([td.get(PREVIOUS), td.get(CURRENT)], dim=1), robot)
        features = reference_features(refs[:, 0], refs[:, 1:], dt=self.dt)[:, 0]
        parts = [frames.flatten(1), features]
        if self.kinematics is not None:
            anchor = state_anchor_error(robot, td.get(CURRENT), self.anchor_mode, self.kinematics)
            parts.append(anchor.to(features.dtype))
        return torch.cat(parts, dim=-1)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        student = TensorDict({self.student_key: self.observation(td)}, batch_size=td.batch_size)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            mean = self.student(student).get(ACTION)
        bound = self.action_bound.to(mean)
        raw = mean.clamp(-bound, bound)  # as the tracking env clips its actions
        td.set(RAW_ACTION, raw)
        return td.set(ACTION, td.get(TARGET)[:, 9:] + self.action_scale.to(raw) * raw)


class OpenLoopController(TensorDictModuleBase):
    """The target frame's joints straight to the PD servos (the paper's open-loop real-robot setting)."""

    def __init__(self):
        super().__init__()
        self.in_keys, self.out_keys = [TARGET], [ACTION]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        return td.set(ACTION, td.get(TARGET)[:, 9:])


class KinematicController(TensorDictModuleBase):
    """The target frame itself (38-d), for the scene's kinematic mode (playback, no dynamics)."""

    def __init__(self):
        super().__init__()
        self.in_keys, self.out_keys = [TARGET], [ACTION]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        return td.set(ACTION, td.get(TARGET))


class LatentVerbController(TensorDictModule):
    """LeVERB-style low level: ``net(cat(z_vl, proprioception)) -> 29 absolute joint targets`` (``"action"``)."""

    def __init__(self, net: nn.Module, *, proprio_key=("observation", "proprio")):
        super().__init__(_Concatenated(net), in_keys=[Z_VL, proprio_key], out_keys=[ACTION])


class _Concatenated(nn.Module):
    """``net(cat(*inputs, dim=-1))``."""

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat(inputs, dim=-1))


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
        **({"intent_memory": Unbounded((c.memory_dim,))} if c.memory_dim else {}),
        **({"origin": Unbounded((STATE_DIM,)), "turned": Unbounded((1,))} if c.odometry == "anchor" else {}),
    )})  # fmt: skip


class HierarchicalPolicy(TensorDictModuleBase):
    """The multi-rate policy; see the module docstring. Each brain is a ``TensorDictModuleBase`` with declared
    keys, called on a TensorDict holding the environment entries it declares plus what the hierarchy writes
    for it (:data:`HIERARCHY_KEYS`: ``"z_vl"`` and the ``("plan", ...)`` entries).

    Args (keyword-only):
        intent: ``... -> "z_vl" [b, D]``, on the envs that plan this step (e.g. :class:`TaskIntent`,
            ``IntentCVAE.inference_module``).
        planner: ``("z_vl", ("plan", "anchor"), ...) -> ("plan", "chunk") [b, H, 38]`` (world), or ``None``.
        controller: ``(("plan", "target"), ...) -> "action" [B, A]`` and optionally ``("plan", "raw_action")
            [B, 29]`` (what its action history records; zeros otherwise), on every env.
        config: :class:`HierarchyConfig`.
        action_key: where the action is written.
        profile: accumulate wall-clock seconds per brain in :attr:`timings` (for benchmarks).
    """

    def __init__(self, *, intent: TensorDictModuleBase, planner: TensorDictModuleBase | None,
                 controller: TensorDictModuleBase, config: HierarchyConfig | None = None, action_key="action",
                 profile: bool = False):
        super().__init__()
        for name, brain in (("intent", intent), ("planner", planner), ("controller", controller)):
            if brain is not None and not (isinstance(brain, TensorDictModuleBase) and brain.in_keys
                                          and brain.out_keys):
                raise TypeError(f"{name} must be a TensorDictModuleBase with in_keys and out_keys, got "
                                f"{type(brain).__name__}")
        self.intent, self.planner, self.controller = intent, planner, controller
        self.config = config or HierarchyConfig()
        self._planner_reads_previous = planner is not None and ANCHOR_PREVIOUS in planner.in_keys
        self.action_key, self.profile = action_key, profile
        self.timings: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        remembers = INTENT_MEMORY in intent.in_keys
        if remembers != (self.config.memory_dim > 0) or remembers != (INTENT_MEMORY in intent.out_keys):
            raise ValueError(f"an intent that keeps a memory reads and writes {INTENT_MEMORY} and needs "
                             f"HierarchyConfig.memory_dim > 0 (got memory_dim={self.config.memory_dim}, in_keys "
                             f"{intent.in_keys}, out_keys {intent.out_keys})")
        if self.config.odometry == "anchor" and (planner is None or self.config.odometry_key not in intent.in_keys):
            raise ValueError(f"HierarchyConfig.odometry='anchor' hands the intent the planning anchor's odometry at "
                             f"{self.config.odometry_key}: it needs a planner and an intent that reads that key "
                             f"(planner {type(planner).__name__}, intent in_keys {intent.in_keys})")
        names = ("step", "cursor", "z_vl", "chunk", "previous_reference", "reference", "action_history",
                 *(("intent_memory",) if remembers else ()),
                 *(("origin", "turned") if self.config.odometry == "anchor" else ()))
        self.state_keys = [(self.config.state_root, n) for n in names]
        planning = [b for b in (intent, planner) if b is not None]
        self._plan_keys, self._control_keys = _environment_keys(*planning), _environment_keys(controller)
        env_keys = list(dict.fromkeys(self._plan_keys + self._control_keys))
        self.in_keys = [self.config.state_key, "is_init", *self.state_keys, *env_keys]
        self.out_keys = [action_key, *[("next", *k) for k in self.state_keys]]

    def state_spec(self) -> Composite:
        """Per-env shapes of the recurrent state (no batch dimensions)."""
        return recurrent_state_spec(self.config)

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """Creates the recurrent state at reset (zeros; the policy initialises it where ``is_init``); the name
        torchrl's ``get_primers_from_module`` looks for."""
        return state_primer(self.config)

    @staticmethod
    def _inputs(flat: TensorDictBase, keys: list, *brains: TensorDictModuleBase) -> TensorDictBase:
        """A TensorDict of the environment entries ``keys`` that ``brains`` declare (a missing one is named)."""
        present = flat.keys(True)
        for key in keys:
            if key not in present:
                names = [type(b).__name__ for b in brains if key in b.in_keys]
                raise KeyError(f"{', '.join(names)} needs key {key!r}, which the environment does not provide")
        return flat.select(*keys)

    def _run(self, name: str, brain: TensorDictModuleBase, td: TensorDictBase) -> TensorDictBase:
        if not self.profile:
            return brain(td)
        start = time.perf_counter()
        out = brain(td)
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
            for name in ("step", "action_history", "z_vl", "intent_memory", "turned"):
                if name in state:
                    state[name][init] = 0
            state["cursor"][init] = self.config.execute  # plan now
            if "origin" in state:
                state["origin"][init] = robot[init]
            state["previous_reference"][init] = robot[init]
            state["reference"][init] = robot[init]
            state["chunk"][init] = robot[init, None].expand(-1, self.config.horizon, -1)
        return state, init

    def _plan(self, flat: TensorDictBase, state: dict[str, torch.Tensor], robot: torch.Tensor) -> None:
        """Intent and planner on the envs whose chunk is used up (``flat``: the observation, flattened)."""
        rows = (state["cursor"].reshape(-1) >= self.config.execute).nonzero().reshape(-1)
        if len(rows) == 0:
            return
        brains = [b for b in (self.intent, self.planner) if b is not None]
        sub = self._inputs(flat, self._plan_keys, *brains)[rows]
        reference = state["reference"][rows]
        anchor = None if self.planner is None else planning_anchor(self.config.condition_on, robot[rows], reference,
                                                                  leash_m=self.config.planning_leash_m)
        if "intent_memory" in state:
            sub.set(INTENT_MEMORY, state["intent_memory"][rows])
        if SIGHTING_ODOMETRY in self.intent.in_keys:
            sub.set(SIGHTING_ODOMETRY, sub.get(self.config.odometry_key))
        if "origin" in state:  # the intent reads the anchor's odometry in place of the robot's
            measured = sub.get(self.config.odometry_key)
            moved = odometry_step(state["origin"][rows], state["turned"][rows, 0], anchor, measured[:, 3])
            state["turned"][rows] = moved[:, 2:3].to(state["turned"].dtype)
            sub.set(self.config.odometry_key, moved.to(measured.dtype))
        sub = self._run("intent", self.intent, sub)
        state["z_vl"][rows] = sub.get(Z_VL).to(state["z_vl"].dtype)
        if "intent_memory" in state:
            state["intent_memory"][rows] = sub.get(INTENT_MEMORY).to(state["intent_memory"].dtype)
        if self.planner is not None:
            sub.set(ANCHOR, anchor)
            if self._planner_reads_previous:  # a motion-context planner
                sub.set(ANCHOR_PREVIOUS, anchor_previous(state["previous_reference"][rows], reference, anchor))
            chunk = self._run("planner", self.planner, sub).get(CHUNK)
            leftover = state["chunk"][rows, self.config.execute :]
            started = state["step"][rows, 0] == 0
            fused = fuse_chunks(leftover, chunk, self.config.fuse)
            state["chunk"][rows] = torch.where(started[:, None, None], chunk, fused)
        state["cursor"][rows] = 0

    def _control(self, flat: TensorDictBase, state: dict[str, torch.Tensor], robot: torch.Tensor,
                 target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The controller on every env: ``(action [B, A], raw [B, 29])``."""
        td = self._inputs(flat, self._control_keys, self.controller).update({
            ROBOT: robot, PREVIOUS: state["previous_reference"], CURRENT: state["reference"], TARGET: target,
            Z_VL: state["z_vl"], HISTORY: state["action_history"]})  # fmt: skip
        td = self._run("controller", self.controller, td)
        raw = td.get(RAW_ACTION, None)
        return td.get(ACTION), torch.zeros_like(target[:, 9:]) if raw is None else raw

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch_shape = tensordict.batch_size
        robot = tensordict.get(self.config.state_key).reshape(-1, STATE_DIM)
        with torch.no_grad():
            state, _ = self._read_state(tensordict, robot)
            flat = tensordict.reshape(-1)
            self._plan(flat, state, robot)
            index = torch.arange(robot.shape[0], device=robot.device)
            target = state["chunk"][index, state["cursor"].reshape(-1)]
            action, raw = self._control(flat, state, robot, target)
        nxt = {"step": state["step"] + 1, "cursor": state["cursor"] + 1, "z_vl": state["z_vl"],
               "chunk": state["chunk"], "previous_reference": state["reference"], "reference": target,
               "action_history": torch.cat([raw[:, None], state["action_history"][:, :-1]], dim=1)}
        for name in ("intent_memory", "origin", "turned"):
            if name in state:
                nxt[name] = state[name]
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


def hierarchical_scene_env(*, config: HierarchyConfig | None = None, num_envs: int = 1, seed: int = 0,
                           **scene_kwargs) -> TransformedEnv:
    """A scene env (``make_env("scene", ...)``) with ``InitTracker`` and the hierarchy's state primer.

    Picklable as ``functools.partial(hierarchical_scene_env, config=..., **scene_kwargs)``, the form
    ``MultiSyncCollector``/``MultiAsyncCollector`` (and torchrl's distributed collectors) build each worker's
    environment from."""
    from physiflow.envs import make_env

    env = make_env("scene", num_envs=num_envs, seed=seed, **scene_kwargs)
    return hierarchical_env(env, config or HierarchyConfig())


def rollout_chunks(generate, start_world: torch.Tensor, z, *, chunks: int, execute: int = 5,
                   fuse: float = 0.0, horizon: int = 10) -> torch.Tensor:
    """Autonomous generation through the hierarchy the policy runs: ``generate(z, state_heading) ->
    chunk_heading [B, horizon, 38]`` as the planner, each chunk conditioned on the last executed frame, the
    frames played back kinematically (:class:`KinematicController`). ``start_world [B, 38]``; ``z [B, D]`` (one
    latent throughout) or ``[B, chunks, D]`` (a latent per chunk); returns the executed world states
    ``[B, chunks * execute, 38]``.

    ``z`` may also be a function ``z(state_world [B, 38], chunk) -> [B, D]``, the latent read afresh before each
    chunk from the state it starts at (an intent that sees where the robot is). One hierarchy runs the whole
    rollout, so that what it keeps between plans (the previous reference frame a motion-context planner reads, the
    chunk that ``fuse`` blends with) carries from one chunk to the next."""
    batch = start_world.shape[0]
    latent_of = z if callable(z) else _per_chunk_latents(z, batch, chunks)
    first = latent_of(start_world, 0)
    config = HierarchyConfig(execute=execute, horizon=horizon, latent_dim=first.shape[-1], fuse=fuse,
                             condition_on="reference")
    intent = TaskIntent(first.clone(), task_key="latent_index")
    policy = HierarchicalPolicy(intent=intent, planner=GeneratorPlanner(generate), controller=KinematicController(),
                                config=config)
    rows = torch.arange(batch, device=start_world.device)
    td = TensorDict({config.state_key: start_world, "latent_index": rows}, batch_size=[batch])
    frames = []
    for step in range(chunks * execute):
        if step and step % execute == 0:  # the hierarchy plans at this step: the latent read from where it starts
            intent.latents.copy_(latent_of(td.get(config.state_key), step // execute))
        frames.append(policy(td).get(ACTION))
        td = td.get("next").update({config.state_key: frames[-1], "latent_index": rows})
    return torch.stack(frames, dim=1)


def _per_chunk_latents(z: torch.Tensor, batch: int, chunks: int):
    """``z [B, D]`` or ``[B, chunks, D]`` as a latent function ``(state, chunk) -> [B, D]``."""
    per_chunk = z if z.dim() == 3 else z[:, None].expand(-1, chunks, -1)
    if per_chunk.shape[:2] != (batch, chunks):
        raise ValueError(f"z: expected [{batch}, D] or [{batch}, {chunks}, D], got {tuple(z.shape)}")
    return lambda state, chunk: per_chunk[:, chunk]
