"""``TaskReadout``: the intent's latent read out in the task oracle's layout, a structured planning latent.

The planner's decomposition (``examples/planner_oracle.py``) showed that a flow model conditioned on
:func:`~physiflow.motion.tasks.task_oracle`'s features (the task, its goal in the robot's heading frame, the side
the instruction names, the chair's facing) follows them in closed loop, where one conditioned on the intent's
256-d ``z_vl`` does not. A ``TaskReadout`` maps what the intent computes (by default the fused vision-language
feature its prior reads, the ego keypoints and the odometry, which hold more of the goal than the prior mean
``z_vl``; :class:`TaskReadoutConfig`) to those features ``[B, ORACLE_DIM]``: the planner is then trained on the
exact features of synthesized motions (:func:`~physiflow.trainers.readout.oracle_flow_stage`) and runs on the
intent's estimate of them.

Where the readout estimates the goal and the chair's facing is :attr:`TaskReadoutConfig.goal_frame`, per task
(:func:`current_frame_tasks`):
* in the robot's **current** heading frame, where its views see them. The estimate is made afresh every tick from
  what the robot sees now, so it sharpens as the robot nears the goal, as a robot servoing on its camera does;
* in the **start** frame, where the instruction was given (the robot's heading frame at the episode's start), which
  does not change over an episode. The readout carries it into the current heading frame with the robot's
  odometry (:func:`~physiflow.modules.chunking.odometry`: what it knows of its own progress), as a robot
  dead-reckons a goal it has seen. The planner's goal then follows the robot exactly.
``"seen"`` (the default) takes the current frame for a task whose goal is an object in the scene (an item, the
chair to walk to) and the start frame for one whose goal the instruction defines (a turn, a distance to walk, the
chair behind a seated robot); ``"current"`` and ``"start"`` take one frame for every task.

:meth:`TaskReadout.features` writes each estimate where the oracle does: the predicted task as a one-hot, its goal
only for a task with one (with the flag), the side only for a sided task (its sign) and the chair's facing (a unit
vector) only for a seated task, so that the planner meets the layout it was trained on. The paper's contract
(``z_vl`` straight to the planner) stays the default of a system without a readout.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from tensordict.nn import TensorDictModule
from torch import nn

from physiflow.modules.checkpoint import config_from_dict, load_weights, read_checkpoint_config, save_checkpoint
from physiflow.modules.chunking import ODOMETRY_DIM
from physiflow.modules.hierarchy import INTENT_MEMORY
from physiflow.modules.intent import INTENT_OUTPUTS
from physiflow.modules.pointer import GoalPointer
from physiflow.motion.synth import STOP_DISTANCE_RANGE_M, STOPS_SHORT_OF_ITEM, navigation_target
from physiflow.motion.tasks import (
    NUM_TASKS,
    ORACLE_CIRCLING,
    ORACLE_DIM,
    ORACLE_FACING,
    ORACLE_GOAL,
    ORACLE_HAS_GOAL,
    ORACLE_PROGRESS,
    ORACLE_SIDE,
    ORACLE_SIDED,
    PROGRESS_ORACLE_DIM,
    TASKS,
    task_spec,
)
from physiflow.robot.conventions import wrap_angle

GOAL_FRAMES = ("seen", "current", "start")  # TaskReadoutConfig.goal_frame (module docstring)


def current_frame_tasks(goal_frame: str) -> torch.Tensor:
    """``[NUM_TASKS]`` bool: the tasks whose goal and facing a readout with ``goal_frame`` estimates in the robot's
    current heading frame (the others in the start frame; see the module docstring)."""
    if goal_frame not in GOAL_FRAMES:
        raise ValueError(f"goal_frame must be one of {GOAL_FRAMES}, got {goal_frame!r}")
    return torch.tensor([goal_frame == "current" or (goal_frame == "seen" and task_spec(t).walks_to_object)
                         for t in TASKS])


@dataclass
class TaskReadoutConfig:
    """What the readout reads of the intent (``inputs``, concatenated in this order, from
    :data:`~physiflow.modules.intent.INTENT_OUTPUTS`: its prior mean ``"z_vl"``, the fused ``"feature"`` the prior is
    computed from, the ego ``"keypoints"`` of the keypoint tower, the ``"odometry"``) and their total width
    (``intent_dim``, :meth:`width_of`), the hidden width of the shared trunk, and the frame of the goal and facing
    estimates (``goal_frame``, :data:`GOAL_FRAMES`; see the module docstring). With ``progress`` the features end
    with the task's progress (:data:`~physiflow.motion.tasks.PROGRESS_ORACLE_DIM`, for a planner trained with
    it): the heading turned from the odometry and, for a circling task, the angle swept around the estimated goal,
    integrated from one plan to the next (:func:`sweep_around`; the readout then keeps a memory). It adds no
    weights: a readout fitted without it can be given it."""

    intent_dim: int = 164
    hidden_dim: int = 128
    inputs: tuple[str, ...] = ("feature", "keypoints", "odometry")
    goal_frame: str = "seen"
    progress: bool = False

    def __post_init__(self):
        if self.goal_frame not in GOAL_FRAMES:
            raise ValueError(f"TaskReadoutConfig.goal_frame must be one of {GOAL_FRAMES}, got {self.goal_frame!r}")
        for name in ("intent_dim", "hidden_dim"):
            if getattr(self, name) <= 0:
                raise ValueError(f"TaskReadoutConfig.{name} must be > 0, got {getattr(self, name)}")
        self.inputs = tuple(self.inputs)
        unknown = [n for n in self.inputs if n not in INTENT_OUTPUTS]
        if unknown or not self.inputs or len(set(self.inputs)) != len(self.inputs):
            raise ValueError(f"TaskReadoutConfig.inputs must be distinct names of {list(INTENT_OUTPUTS)}, got "
                             f"{list(self.inputs)}")

    def width_of(self, intent) -> int:
        """The width of what ``intent`` (an :class:`~physiflow.modules.intent.IntentCVAE`) gives this readout; a
        ``ValueError`` if it has no keypoints to give."""
        if "keypoints" in self.inputs and intent.config.vision_tower != "keypoints":
            raise ValueError(f"the readout reads keypoints; the intent's vision tower is "
                             f"{intent.config.vision_tower!r}")
        widths = {"z_vl": intent.config.latent_dim, "feature": intent.config.fusion_dim,
                  "odometry": ODOMETRY_DIM,
                  "keypoints": 2 * intent.vision.config.keypoints if "keypoints" in self.inputs else 0}
        return sum(widths[name] for name in self.inputs)


def _task_masks() -> dict[str, torch.Tensor]:
    """Per task (``[NUM_TASKS]`` floats): whether its oracle holds a goal, a side, a chair's facing, and whether
    its progress holds the angle swept around its goal."""
    return {"goal": torch.tensor([float(task_spec(t).goal is not None) for t in TASKS]),
            "side": torch.tensor([float(t in ORACLE_SIDED) for t in TASKS]),
            "facing": torch.tensor([float(task_spec(t).seated) for t in TASKS]),
            "circling": torch.tensor([float(t in ORACLE_CIRCLING) for t in TASKS])}


_TASK_MASKS = _task_masks()


def oracle_layout(task: torch.Tensor, goal: torch.Tensor, side: torch.Tensor, facing: torch.Tensor,
                  odometry: torch.Tensor, *, sweep: torch.Tensor | None = None
                  ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """Estimates of the task (ids ``[B]``), its goal ``[B, 2]`` and the chair's facing ``[B, 2]`` (both in the
    current heading frame) and the side ``[B]`` written where :func:`~physiflow.motion.tasks.task_oracle` has them
    ``[B, ORACLE_DIM]``: the task as a one-hot, its goal only for a task with one (with the flag), the side only
    for a sided task (its sign) and the facing (a unit vector) only for a seated task, so that a planner meets the
    layout it was trained on. With ``sweep [B, PROGRESS_MEMORY_DIM]`` (the memory of the last plan, zeros at an
    episode's start) the task's progress follows, from ``odometry [B, 4]`` (``[B, PROGRESS_ORACLE_DIM]``), the side
    is the one held since the episode's first plan (:func:`hold_side`), and ``(features, sweep)`` is returned, the
    memory to hand back at the next plan."""
    dtype = goal.dtype
    masks = {k: v.to(device=goal.device, dtype=dtype)[task] for k, v in _TASK_MASKS.items()}
    features = torch.zeros(len(task), ORACLE_DIM if sweep is None else PROGRESS_ORACLE_DIM, dtype=dtype,
                           device=goal.device)
    features[:, :NUM_TASKS] = F.one_hot(task, NUM_TASKS).to(dtype)
    features[:, ORACLE_GOAL] = goal * masks["goal"][:, None]
    features[:, ORACLE_HAS_GOAL] = masks["goal"]
    side = torch.sign(side) if sweep is None else hold_side(side, sweep)
    features[:, ORACLE_SIDE] = side * masks["side"]
    features[:, ORACLE_FACING] = F.normalize(facing, dim=-1) * masks["facing"][:, None]
    if sweep is None:
        return features
    swept, sweep = sweep_around(goal, odometry, sweep)
    features[:, ORACLE_PROGRESS] = torch.stack(
        [odometry[:, 2] / torch.pi, swept * masks["circling"] / (2 * torch.pi)], dim=-1)
    return features, torch.cat([sweep, side[:, None]], dim=-1)


class TaskReadout(nn.Module):
    """The intent's outputs ``[B, intent_dim]`` (``config.inputs``, concatenated) -> task logits ``[B, NUM_TASKS]``,
    goal ``[B, 2]`` (m), side ``[B]`` and chair facing ``[B, 2]`` (cos, sin), goal and facing in
    ``config.goal_frame`` (:meth:`forward`); with the odometry, the oracle layout in the current heading frame
    ``[B, ORACLE_DIM]`` (:meth:`features`)."""

    def __init__(self, config: TaskReadoutConfig | None = None):
        super().__init__()
        self.config = c = config or TaskReadoutConfig()
        self.trunk = nn.Sequential(nn.Linear(c.intent_dim, c.hidden_dim), nn.SiLU(),
                                   nn.Linear(c.hidden_dim, c.hidden_dim), nn.SiLU())
        self.heads = nn.Linear(c.hidden_dim, NUM_TASKS + 5)  # task logits, goal (2), side, facing (2)
        for name, mask in _TASK_MASKS.items():  # which of its heads each task trains (TaskReadoutLoss)
            self.register_buffer(f"{name}_mask", mask.clone(), persistent=False)
        self.register_buffer("current_frame_mask", current_frame_tasks(c.goal_frame), persistent=False)
        self.register_buffer("pointed_mask", torch.tensor([task_spec(t).walks_to_object for t in TASKS]),
                             persistent=False)

    @property
    def out_dim(self) -> int:
        """Width of :meth:`features` (the planner's latent)."""
        return PROGRESS_ORACLE_DIM if self.config.progress else ORACLE_DIM

    def with_progress(self, progress: bool) -> TaskReadout:
        """This readout's weights in a readout that hands the planner the task's progress or not
        (``TaskReadoutConfig.progress`` adds no weights), in eval mode."""
        readout = TaskReadout(dataclasses.replace(self.config, progress=progress))
        readout.load_state_dict(self.state_dict())
        return readout.eval()

    def memory_width(self, *, remember: bool = False) -> int:
        """What :meth:`inference_module` keeps between plans (``HierarchyConfig.memory_dim``): the sweep's
        :data:`PROGRESS_MEMORY_DIM` with ``config.progress``, then with ``remember`` the pointer's
        :data:`POINTER_MEMORY_DIM`."""
        return PROGRESS_MEMORY_DIM * self.config.progress + POINTER_MEMORY_DIM * remember

    def forward(self, z: torch.Tensor) -> dict[str, torch.Tensor]:
        if z.ndim != 2 or z.shape[1] != self.config.intent_dim:
            raise ValueError(f"z: expected [B, {self.config.intent_dim}] intent outputs {list(self.config.inputs)}, "
                             f"got {tuple(z.shape)}")
        out = self.heads(self.trunk(z))
        return {"task_logits": out[:, :NUM_TASKS], "goal": out[:, NUM_TASKS : NUM_TASKS + 2],
                "side": out[:, NUM_TASKS + 2], "facing": out[:, NUM_TASKS + 3 :]}

    def features(self, z: torch.Tensor, odometry: torch.Tensor, pointed: dict[str, torch.Tensor] | None = None,
                 sweep: torch.Tensor | None = None, sighting: torch.Tensor | None = None
                 ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """The estimates in :func:`~physiflow.motion.tasks.task_oracle`'s layout ``[B, out_dim]``, seen from
        where ``odometry [B, 4]`` says the robot is (see the module docstring). ``pointed``: a
        :class:`~physiflow.modules.pointer.GoalPointer`'s ``"place" [B, 2]`` of the named object in the current
        heading frame and ``"visible" [B]``: where it sees the object, the goal of a walk to an object comes from
        it (:func:`goal_from_place`) instead of the readout's estimate.

        With ``config.progress``, ``sweep [B, PROGRESS_MEMORY_DIM]`` (:func:`oracle_layout`'s memory, zeros at an
        episode's start) is required and ``(features, sweep)`` is returned, the sweep to hand back at the next
        plan.

        ``sighting [B, 4]``: the odometry of the robot whose views saw what the readout estimates in the current
        frame (the current-frame tasks' goal and facing), where ``odometry`` is another's (the planning anchor's):
        those estimates are moved from that robot's heading frame into ``odometry``'s (:func:`reframe`). The
        ``pointed`` place is in ``odometry``'s current frame."""
        if odometry.shape != (len(z), ODOMETRY_DIM):
            raise ValueError(f"odometry: expected [{len(z)}, {ODOMETRY_DIM}], got {tuple(odometry.shape)}")
        if self.config.progress and (sweep is None or sweep.shape != (len(z), PROGRESS_MEMORY_DIM)):
            raise ValueError(f"sweep: a readout with progress needs its memory [{len(z)}, {PROGRESS_MEMORY_DIM}], "
                             f"got {None if sweep is None else tuple(sweep.shape)}")
        raw = self(z)
        task = raw["task_logits"].argmax(dim=-1)
        moved = start_to_current(raw, odometry.to(z.dtype))
        seen = raw if sighting is None else reframe(raw, sighting.to(z.dtype), odometry.to(z.dtype))
        current = self.current_frame_mask[task][:, None]
        out = raw | {k: torch.where(current, seen[k], moved[k]) for k in ("goal", "facing")}
        if pointed is not None:
            use = (self.pointed_mask[task] & pointed["visible"].to(torch.bool))[:, None]
            out["goal"] = torch.where(use, goal_from_place(task, pointed["place"].to(z.dtype), odometry.to(z.dtype)),
                                      out["goal"])
        return oracle_layout(task, out["goal"], out["side"], out["facing"], odometry.to(z.dtype),
                             sweep=sweep.to(z.dtype) if self.config.progress else None)

    def inference_module(self, intent, *, tokenizer=None, out_keys=("z_vl",), pointer=None, remember: bool = False,
                         state_key=("observation", "state"), sighting_key=None) -> TensorDictModule:
        """The intent's 10 Hz path followed by the readout as a ``TensorDictModule`` (the keys of
        ``intent.inference_module``) writing the planner's latent ``[B, out_dim]``. With a ``pointer``
        (:class:`~physiflow.modules.pointer.GoalPointer`) it also reads the robot's state at ``state_key``, and the
        goals of the walks to an object come from where the pointer sees the object (:meth:`features`); with
        ``remember`` also from where it last saw it, carried by the odometry (:func:`carry_pointed`). With
        ``remember`` or ``config.progress`` the module keeps a memory
        (:data:`~physiflow.modules.hierarchy.INTENT_MEMORY`, :meth:`memory_width` wide, for a hierarchy whose
        ``memory_dim`` is that). With ``sighting_key`` it also reads the odometry of the robot whose views it sees
        there (:data:`~physiflow.modules.hierarchy.SIGHTING_ODOMETRY`), for an odometry that is another's
        (:meth:`features`' ``sighting``)."""
        if not intent.config.odometry:
            raise ValueError("the readout carries its estimates with the robot's odometry: the intent must read it "
                             "(IntentCVAEConfig.odometry=True)")
        if remember and pointer is None:
            raise ValueError("remember=True keeps where the pointer last saw the object: it needs a pointer")
        prior = intent.inference_module(tokenizer=tokenizer)
        memory = [INTENT_MEMORY] if self.memory_width(remember=remember) else []
        sighting = [] if sighting_key is None else [sighting_key]
        in_keys = [*prior.in_keys, *([state_key] if pointer is not None else []), *sighting, *memory]
        return TensorDictModule(_ReadPrior(prior.module, self, pointer, remember=remember, sighting=bool(sighting)),
                                in_keys=in_keys, out_keys=[*out_keys, *memory])

    def save(self, path: str | Path) -> Path:
        return save_checkpoint(self, path, kind="TaskReadout", config=dataclasses.asdict(self.config))

    @classmethod
    def load(cls, path: str | Path, *, device: str | torch.device = "cpu") -> TaskReadout:
        config, _ = read_checkpoint_config(path, kind="TaskReadout")
        config.setdefault("goal_frame", "start")  # readouts saved before the field existed estimated at the start
        return load_weights(cls(config_from_dict(TaskReadoutConfig, config, source=path)), path).to(device).eval()


class _ReadPrior(nn.Module):
    def __init__(self, prior: nn.Module, readout: TaskReadout, pointer: GoalPointer | None = None, *,
                 remember: bool = False, sighting: bool = False):
        super().__init__()
        self.prior, self.readout, self.pointer = prior, readout, pointer
        self.remember, self.sighting = remember, sighting

    def forward(self, ego, exo, texts, odometry, *rest):
        outputs = self.prior.outputs(ego, exo, texts, odometry)
        z = torch.cat([outputs[n] for n in self.readout.config.inputs], -1)
        rest = list(rest)
        state = rest.pop(0) if self.pointer is not None else None
        sighting = rest.pop(0) if self.sighting else None
        memory = rest[-1].to(z.dtype) if self.readout.memory_width(remember=self.remember) else None
        sweep_width = self.readout.memory_width()
        pointed = None
        if self.pointer is not None:
            task = self.readout(z)["task_logits"].argmax(dim=-1)
            pointed = self.pointer.point(ego, texts, state.reshape(len(z), -1), task)
            if sighting is not None:  # seen from the measured robot: into the frame of the odometry the readout reads
                place = reframe_point(pointed["place"].to(z.dtype), sighting.to(z.dtype), odometry.to(z.dtype))
                pointed = pointed | {"place": place}
        kept = []
        if self.remember:
            pointed, remembered = carry_pointed(pointed, memory[:, sweep_width:], odometry.to(z.dtype))
            kept.append(remembered)
        if not self.readout.config.progress:
            features = self.readout.features(z, odometry, pointed, sighting=sighting)
        else:
            features, sweep = self.readout.features(z, odometry, pointed, memory[:, :sweep_width], sighting=sighting)
            kept.insert(0, sweep)
        return (features, torch.cat(kept, dim=-1)) if kept else features


SWEEP_MEMORY_DIM = 3
"""What :func:`sweep_around` keeps between plans: the robot's bearing around the goal at the last plan (rad, in the
start frame), the angle swept so far (rad) and whether it has planned before (1) or not (0, an episode's start)."""

PROGRESS_MEMORY_DIM = SWEEP_MEMORY_DIM + 1
"""What a readout with progress keeps between plans (:func:`oracle_layout`): the sweep's
:data:`SWEEP_MEMORY_DIM`, then the side held since the episode's first plan (:func:`hold_side`)."""


def _planned_before(memory: torch.Tensor) -> torch.Tensor:
    """``[B]`` bool: whether the readout's ``memory [B, >= SWEEP_MEMORY_DIM]`` comes from an earlier plan of the
    episode (its sweep's flag), not an episode's start (zeros)."""
    return memory[:, 2] > 0.5


def hold_side(side: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
    """``[B]`` the side a plan uses (+1, -1; 0 for an estimate of exactly 0): the sign of the estimate ``side [B]``
    at an episode's first plan, then the one held in ``memory [B, PROGRESS_MEMORY_DIM]`` (its last number, once its
    sweep has started). An instruction is given once: the arm it names stays the same arm, and a loop whose
    direction it leaves open goes on the way it was begun, where the estimate would flip from plan to plan."""
    return torch.where(_planned_before(memory), memory[:, SWEEP_MEMORY_DIM], torch.sign(side))


def sweep_around(goal: torch.Tensor, odometry: torch.Tensor, memory: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """The angle the robot has swept around ``goal [B, 2]`` (in the current heading frame) since the episode's
    start, integrated plan by plan: ``(swept [B] rad, memory [B, SWEEP_MEMORY_DIM])`` from the robot's
    ``odometry [B, 4]`` and the ``memory [B, >= SWEEP_MEMORY_DIM]`` of the last plan (zeros at the start: nothing
    swept). Each plan adds the change of the robot's bearing around the goal (wrapped to [-pi, pi)), so the
    bearing's turns add up."""
    around = odometry[:, :2] - current_to_start(goal, odometry)
    bearing = torch.atan2(around[:, 1], around[:, 0])
    started = _planned_before(memory)
    step = wrap_angle(bearing - memory[:, 0])
    swept = torch.where(started, memory[:, 1] + step, torch.zeros_like(bearing))
    return swept, torch.stack([bearing, swept, torch.ones_like(bearing)], dim=-1)


POINTER_MEMORY_DIM = 3
"""What a readout with a pointer keeps between plans: the named object's last seen place in the start frame (x, y)
and whether it has been seen (1) or not (0)."""

POINTER_NEAR_M = 0.6
"""Once the remembered object is nearer than this (m), the pointer's sightings are no longer taken: close up the
object slides off the bottom of the ego view, and the place the pointer reads jumps (chosen with
the sweep in ``runs/system_candidates/session24/README.md``)."""


def _rotate(v: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """``v [B, 2]`` turned by ``angle [B]`` (rad, counter-clockwise)."""
    c, s = torch.cos(angle), torch.sin(angle)
    return torch.stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1]], dim=-1)


def current_to_start(point: torch.Tensor, odometry: torch.Tensor) -> torch.Tensor:
    """``point [B, 2]`` in the current heading frame moved into the start's, by ``odometry [B, 4]`` (the inverse of
    :func:`start_to_current_point`)."""
    return odometry[:, :2] + _rotate(point, odometry[:, 2])


def start_to_current_point(point: torch.Tensor, odometry: torch.Tensor) -> torch.Tensor:
    """``point [B, 2]`` in the start's heading frame moved into the current one, by ``odometry [B, 4]``."""
    return _rotate(point - odometry[:, :2], -odometry[:, 2])


def carry_pointed(seen: dict[str, torch.Tensor], memory: torch.Tensor, odometry: torch.Tensor, *,
                  near_m: float = POINTER_NEAR_M) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """What the pointer ``seen`` now (``"place" [B, 2]``, ``"visible" [B]``) with what it saw before (``memory
    [B, POINTER_MEMORY_DIM]``): ``(pointed, memory)``, the place now where it sees the object, else the last seen
    place carried into the current heading frame by ``odometry [B, 4]`` (``"visible"``: seen now or before), and
    the memory to keep (the place now, in the start frame, where it sees the object).

    Once the remembered place is nearer than ``near_m`` (m), sightings are no longer taken: the remembered place,
    carried by the odometry, stands (:data:`POINTER_NEAR_M`)."""
    if near_m < 0:
        raise ValueError(f"near_m must be >= 0, got {near_m}")
    before = memory[:, 2] > 0.5
    remembered = start_to_current_point(memory[:, :2], odometry)
    near = before & (torch.linalg.vector_norm(remembered, dim=-1) < near_m)
    visible = seen["visible"].to(torch.bool) & ~near
    place = torch.where(visible[:, None], seen["place"], remembered)
    now = torch.cat([current_to_start(seen["place"], odometry), torch.ones_like(memory[:, 2:])], dim=-1)
    return {"place": place, "visible": visible | before}, torch.where(visible[:, None], now, memory)


def goal_from_place(task: torch.Tensor, place: torch.Tensor, odometry: torch.Tensor) -> torch.Tensor:
    """``[B, 2]`` the goal (in the current heading frame) of the walks to an object (task ids ``[B]``) from the
    object's ``place [B, 2]`` there: the object itself (the chair's seat, the item to circle), or for a walk that
    stops short of its item (:data:`~physiflow.motion.synth.STOPS_SHORT_OF_ITEM`) the point the middle of the
    stop distances short of it on the line from the start (:func:`~physiflow.motion.synth.navigation_target`),
    found through the ``odometry [B, 4]``."""
    item = current_to_start(place, odometry)
    stop = float(sum(STOP_DISTANCE_RANGE_M)) / 2
    target = torch.as_tensor(navigation_target(item.detach().cpu().numpy(), stop), dtype=place.dtype,
                             device=place.device)
    short = _STOPS_SHORT[task.cpu()].to(place.device)
    return torch.where(short[:, None], start_to_current_point(target, odometry), place)


_STOPS_SHORT = torch.tensor([t in STOPS_SHORT_OF_ITEM for t in TASKS])  # [NUM_TASKS], by task id


def reframe_point(point: torch.Tensor, seen_from: torch.Tensor, odometry: torch.Tensor) -> torch.Tensor:
    """``point [B, 2]`` moved from the current heading frame of the robot at ``seen_from [B, 4]`` (its odometry)
    into that of ``odometry [B, 4]``: both measured since the same start, e.g. what the measured robot's camera saw,
    for a planner at the planning anchor."""
    return start_to_current_point(current_to_start(point, seen_from), odometry)


def reframe(estimates: dict[str, torch.Tensor], seen_from: torch.Tensor, odometry: torch.Tensor
            ) -> dict[str, torch.Tensor]:
    """``estimates``' goal ``[B, 2]`` (:func:`reframe_point`) and facing ``[B, 2]`` moved from the current heading
    frame of the robot at ``seen_from [B, 4]`` into that of ``odometry [B, 4]``."""
    return estimates | {"goal": reframe_point(estimates["goal"], seen_from, odometry),
                        "facing": _rotate(estimates["facing"], seen_from[:, 2] - odometry[:, 2])}


def start_to_current(estimates: dict[str, torch.Tensor], odometry: torch.Tensor) -> dict[str, torch.Tensor]:
    """``estimates``' goal ``[B, 2]`` and facing ``[B, 2]`` moved from the start's heading frame into the current
    one, by ``odometry [B, 4]`` (x, y since the start in its heading frame, heading turned, time)."""
    return estimates | {"goal": start_to_current_point(estimates["goal"], odometry),
                        "facing": _rotate(estimates["facing"], -odometry[:, 2])}


class _OracleFeatures(nn.Module):
    def __init__(self, progress: bool):
        super().__init__()
        self.progress = progress

    def forward(self, oracle: torch.Tensor, odometry: torch.Tensor, *memory: torch.Tensor):
        odometry = odometry.to(oracle.dtype)
        start = {"goal": oracle[:, ORACLE_GOAL], "facing": oracle[:, ORACLE_FACING]}
        moved = start_to_current(start, odometry)
        task = oracle[:, :NUM_TASKS].argmax(dim=-1)
        return oracle_layout(task, moved["goal"], oracle[:, ORACLE_SIDE], moved["facing"], odometry,
                             sweep=memory[0].to(oracle.dtype) if self.progress else None)


class OracleIntent(TensorDictModule):
    """A perfect intent, for the hierarchy (the ``oracle_intent`` variant of
    :class:`~physiflow.modules.system.PhysiFlowSystem`): the scene's ``oracle_key`` (``[B, ORACLE_DIM]``, what is
    known when the instruction is given, in the start's heading frame) carried into the current heading frame by
    the odometry at ``odometry_key`` ``[B, 4]``, as a readout that estimated it exactly would (:func:`oracle_layout`;
    with ``progress`` the task's progress too, integrated in a memory at
    :data:`~physiflow.modules.hierarchy.INTENT_MEMORY` of :data:`PROGRESS_MEMORY_DIM`, for a hierarchy whose
    ``memory_dim`` is that). Swapped in for the intent, it shows what the planner and the tracker do with the exact
    goal, in the world."""

    def __init__(self, *, progress: bool, oracle_key=("oracle", "instruction"),
                 odometry_key=("observation", "odometry"), out_key="z_vl"):
        memory = [INTENT_MEMORY] if progress else []
        super().__init__(_OracleFeatures(progress), in_keys=[oracle_key, odometry_key, *memory],
                         out_keys=[out_key, *memory])
        self.memory_width = PROGRESS_MEMORY_DIM * progress
