"""``PhysiFlowSystem``: the trained brains in one folder, and the hierarchical policies built from them.

Variants (what the nine-task evaluation compares):

* ``"physiflow"`` — CVAE prior -> flow model (after stage 4) -> chunk execution -> controller;
* ``"no_stage4"`` — the same with the flow model before physics-aware fine-tuning;
* ``"no_curriculum"`` — CVAE and flow model of the same stages with the CVAE trained without its
  two-phase curriculum (uniform weights from the start); a system with a readout reads that CVAE through its own
  ``readout_no_curriculum``, fitted on it the same way;
* ``"ground_truth_motion"`` — the scene's own motion instead of the flow model (an upper bound);
* ``"leverb"`` — the LeVERB-style baseline: ``z_vl`` + proprioception straight to joint targets;
* ``"oracle_intent"`` (a diagnostic, :data:`DIAGNOSTIC_VARIANTS`, not in Table II) — the flow model of a system whose
  planner reads the task oracle's features, driven by a perfect intent
  (:class:`~physiflow.modules.readout.OracleIntent`) instead of the intent and readout: what the planner and the
  controller do with the exact goal.

A system with a ``readout`` (:class:`~physiflow.modules.readout.TaskReadout`) plans on the intent's latent read out
in the task oracle's layout instead of ``z_vl`` itself: its flow models are trained on those features
(:func:`~physiflow.trainers.readout.oracle_flow_stage`) and its hierarchy's ``latent_dim`` is theirs; its
LeVERB-style baseline still reads ``z_vl`` (its policy's hierarchy takes the intent's width). A system with a readout
may also have a ``pointer`` (:class:`~physiflow.modules.pointer.GoalPointer`): the goals of the walks to an object
then come from where it sees the object (and with ``HierarchyConfig.memory_dim =``
:data:`~physiflow.modules.readout.POINTER_MEMORY_DIM` where it last saw it)
(:meth:`TaskReadout.features <physiflow.modules.readout.TaskReadout.features>`).

Modes (how the motion reaches the robot): ``"kinematic"`` (played back, no dynamics: tests semantics),
``"open_loop"`` (the frames' joints straight to the PD servos), ``"physics"`` (closed loop through the
student tracker; the LeVERB baseline always acts itself, so it has only this mode).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import shutil
from pathlib import Path

import torch

from physiflow.modules.checkpoint import config_from_dict, read_json
from physiflow.modules.flow import MotionFlowMatcher
from physiflow.modules.hierarchy import (
    SIGHTING_ODOMETRY,
    GeneratorPlanner,
    HierarchicalPolicy,
    HierarchyConfig,
    KinematicController,
    LatentVerbController,
    OpenLoopController,
    ReferencePlanner,
    TaskIntent,
    TrackerController,
)
from physiflow.modules.intent import IntentCVAE
from physiflow.modules.leverb import LatentVerbPolicy
from physiflow.modules.pointer import GoalPointer
from physiflow.modules.readout import OracleIntent, TaskReadout
from physiflow.modules.tokenizer import load_tokenizer
from physiflow.modules.tracker import MotionTracker
from physiflow.motion.tasks import ORACLE_DIM, PROGRESS_ORACLE_DIM

VARIANTS = ("physiflow", "no_stage4", "no_curriculum", "ground_truth_motion", "leverb")
"""The variants of Table II (what ``eval tasks`` runs by default)."""
DIAGNOSTIC_VARIANTS = ("oracle_intent",)
"""Variants that swap a brain for an oracle, to decompose a failure (run when named)."""
KNOWN_VARIANTS = VARIANTS + DIAGNOSTIC_VARIANTS
MODES = ("kinematic", "open_loop", "physics")
SYSTEM_FILE = "system.json"
BRAIN_FILES = {"intent": "intent_cvae.safetensors", "tracker": "tracker.safetensors", "flow": "flow.safetensors",
               "flow_no_stage4": "flow_no_stage4.safetensors", "leverb": "leverb.safetensors",
               "intent_no_curriculum": "intent_cvae_no_curriculum.safetensors",
               "flow_no_curriculum": "flow_no_curriculum.safetensors", "readout": "task_readout.safetensors",
               "readout_no_curriculum": "task_readout_no_curriculum.safetensors", "pointer": "goal_pointer.safetensors"}


def scene_mode(mode: str) -> str:
    """The scene environment's ``mode`` for an evaluation mode."""
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; expected one of {list(MODES)}")
    return "kinematic" if mode == "kinematic" else "physics"


class GroundTruthSystem:
    """The tracker alone, on the scene's ground-truth motion (the ``ground_truth_motion`` variant): the
    measure of the controller in the world, with no intent or planner to train. Reads no pixels."""

    reads_pixels = False
    image_size = 64  # unused: no brain reads the cameras

    @property
    def scene_views(self) -> dict:
        return {"image_size": self.image_size}

    def __init__(self, tracker: MotionTracker, *, hierarchy: HierarchyConfig | None = None):
        self.tracker, self.hierarchy = tracker, hierarchy or HierarchyConfig()

    def available(self, variant: str, mode: str) -> bool:
        scene_mode(mode)
        return variant == "ground_truth_motion"

    def policy(self, variant: str = "ground_truth_motion", mode: str = "physics", *, profile: bool = False,
               action_key: str = "action") -> HierarchicalPolicy:
        if not self.available(variant, mode):
            raise ValueError(f"a GroundTruthSystem runs only 'ground_truth_motion', not {variant!r}")
        from physiflow.motion.tasks import NUM_TASKS

        controller = {"kinematic": KinematicController, "open_loop": OpenLoopController,
                      "physics": lambda: TrackerController(self.tracker)}[mode]()
        intent = TaskIntent(torch.zeros(NUM_TASKS, self.hierarchy.latent_dim))  # no brain reads z here
        return HierarchicalPolicy(intent=intent, planner=ReferencePlanner(), controller=controller,
                                  config=self.hierarchy, profile=profile, action_key=action_key)


class PhysiFlowSystem:
    """The brains of one training run (any may be ``None`` except the intent and the tracker)."""

    reads_pixels = True

    def __init__(self, *, intent: IntentCVAE, tracker: MotionTracker, flow: MotionFlowMatcher | None = None,
                 flow_no_stage4: MotionFlowMatcher | None = None, leverb: LatentVerbPolicy | None = None,
                 intent_no_curriculum: IntentCVAE | None = None, flow_no_curriculum: MotionFlowMatcher | None = None,
                 readout: TaskReadout | None = None, readout_no_curriculum: TaskReadout | None = None,
                 pointer: GoalPointer | None = None, hierarchy: HierarchyConfig | None = None,
                 siglip: str | None = None):
        _check_readouts(intent, readout, intent_no_curriculum, readout_no_curriculum)
        if readout is not None and flow is not None and flow.config.latent_dim != readout.out_dim:
            raise ValueError(f"flow reads a latent of {flow.config.latent_dim}; the readout writes {readout.out_dim} "
                             f"(TaskReadoutConfig.progress={readout.config.progress}: a flow trained on the task's "
                             "progress reads the features with it)")
        self.intent, self.tracker, self.flow = intent.eval(), tracker, flow
        if pointer is not None and readout is None:
            raise ValueError("a pointer gives the readout's goals: a system with a pointer needs a readout")
        self.readout = None if readout is None else readout.eval()
        self.pointer = None if pointer is None else pointer.eval()
        self.flow_no_stage4, self.leverb = flow_no_stage4, leverb
        self.intent_no_curriculum, self.flow_no_curriculum = intent_no_curriculum, flow_no_curriculum
        self.readout_no_curriculum = None if readout_no_curriculum is None else readout_no_curriculum.eval()
        chunk = {} if flow is None else {"horizon": flow.config.chunk_frames}  # the 50 Hz frames a plan holds
        memory = 0 if readout is None else readout.memory_width()  # a readout with progress integrates a sweep
        self.hierarchy = hierarchy or HierarchyConfig(latent_dim=self.planning_latent_dim, memory_dim=memory, **chunk)
        self.siglip = siglip
        self.tokenizer = load_tokenizer(siglip)

    @property
    def planning_latent_dim(self) -> int:
        """Width of what the intent hands the planner: ``z_vl``, or the readout's features."""
        return self.intent.config.latent_dim if self.readout is None else self.readout.out_dim

    @property
    def image_size(self) -> int:
        return self.intent.config.image_size

    @property
    def scene_views(self) -> dict:
        """The scene settings of the views the intent reads (:attr:`IntentCVAE.scene_views`)."""
        return self.intent.scene_views

    def available(self, variant: str, mode: str) -> bool:
        """Whether the system can run ``variant`` in ``mode``."""
        needs = {"physiflow": self.flow, "no_stage4": self.flow_no_stage4, "leverb": self.leverb,
                 "no_curriculum": self.flow_no_curriculum if self.intent_no_curriculum is not None else None}
        if variant == "leverb" and mode != "physics":
            return False
        if variant == "oracle_intent":
            return self.flow is not None and self.flow.config.latent_dim in (ORACLE_DIM, PROGRESS_ORACLE_DIM)
        return variant == "ground_truth_motion" or needs.get(variant) is not None

    def policy(self, variant: str = "physiflow", mode: str = "physics", *, profile: bool = False,
               hierarchy: HierarchyConfig | None = None, action_key: str = "action") -> HierarchicalPolicy:
        """The :class:`HierarchicalPolicy` of a variant in a mode (see the module docstring)."""
        if variant not in KNOWN_VARIANTS:
            raise ValueError(f"unknown variant {variant!r}; expected one of {list(KNOWN_VARIANTS)}")
        scene_mode(mode)
        if not self.available(variant, mode):
            raise ValueError(f"variant {variant!r} cannot run in mode {mode!r} with this system")
        hierarchy = hierarchy or self.hierarchy
        cvae = self.intent_no_curriculum if variant == "no_curriculum" else self.intent
        readout = self.readout_no_curriculum if variant == "no_curriculum" else self.readout
        if variant == "leverb":  # reads z_vl itself, with or without a readout (so it keeps no readout memory);
            # without a planner there is no planning anchor: it reads the robot's odometry whatever hierarchy.odometry
            config = dataclasses.replace(hierarchy, latent_dim=cvae.config.latent_dim, memory_dim=0, odometry="robot")
            return HierarchicalPolicy(intent=cvae.inference_module(tokenizer=self.tokenizer), planner=None,
                                      controller=LatentVerbController(self.leverb), profile=profile, config=config,
                                      action_key=action_key)
        if variant == "oracle_intent":
            return self._oracle_intent_policy(mode, hierarchy, profile=profile, action_key=action_key)
        remember = self._remembers(hierarchy)
        intent = (cvae.inference_module(tokenizer=self.tokenizer) if readout is None
                  else readout.inference_module(cvae, tokenizer=self.tokenizer, pointer=self.pointer,
                                                remember=remember, state_key=hierarchy.state_key,
                                                sighting_key=SIGHTING_ODOMETRY if hierarchy.sighting_odometry
                                                else None))
        planner = {"physiflow": lambda: GeneratorPlanner(self.flow), "ground_truth_motion": ReferencePlanner,
                   "no_stage4": lambda: GeneratorPlanner(self.flow_no_stage4),
                   "no_curriculum": lambda: GeneratorPlanner(self.flow_no_curriculum)}[variant]()
        return HierarchicalPolicy(intent=intent, planner=planner, controller=self._controller(mode), config=hierarchy,
                                  profile=profile, action_key=action_key)

    def with_tracker(self, tracker: MotionTracker) -> PhysiFlowSystem:
        """This system with ``tracker`` as its controller (the other brains shared, not copied)."""
        if not isinstance(tracker, MotionTracker):
            raise TypeError(f"tracker must be a MotionTracker, got {type(tracker).__name__}")
        system = copy.copy(self)
        system.tracker = tracker
        return system

    def _oracle_intent_policy(self, mode: str, hierarchy: HierarchyConfig, **kwargs) -> HierarchicalPolicy:
        """The flow model and the controller of ``mode`` driven by :class:`OracleIntent` (the hierarchy's memory
        resized to the oracle's)."""
        intent = OracleIntent(progress=self.flow.config.latent_dim == PROGRESS_ORACLE_DIM,
                              odometry_key=hierarchy.odometry_key)
        config = dataclasses.replace(hierarchy, latent_dim=self.flow.config.latent_dim, memory_dim=intent.memory_width)
        return HierarchicalPolicy(intent=intent, planner=GeneratorPlanner(self.flow), controller=self._controller(mode),
                                  config=config, **kwargs)

    def _controller(self, mode: str):
        return {"kinematic": KinematicController, "open_loop": OpenLoopController,
                "physics": lambda: TrackerController(self.tracker)}[mode]()

    def _remembers(self, hierarchy: HierarchyConfig) -> bool:
        """Whether the readout keeps where the pointer last saw the object, from ``hierarchy.memory_dim`` (a
        ``ValueError`` for a width the readout cannot keep)."""
        if self.readout is None:
            return False
        widths = {self.readout.memory_width(remember=r): r for r in (False, True)[: 1 + (self.pointer is not None)]}
        if hierarchy.memory_dim not in widths:
            raise ValueError(f"HierarchyConfig.memory_dim={hierarchy.memory_dim}: this system's readout keeps one of "
                             f"{sorted(widths)} numbers (with a pointer, also where it last saw the object)")
        return widths[hierarchy.memory_dim]

    # ----------------------------------------------------------------- folder
    def save(self, root: str | Path) -> Path:
        """Every brain as safetensors plus ``system.json`` (hierarchy config, tokenizer source); a brain that two
        names share (the ``no_curriculum`` variant's flow model may be the system's own) is written once."""
        root = Path(root)
        root.mkdir(parents=True, exist_ok=True)
        files, written = {}, {}
        for name, filename in BRAIN_FILES.items():
            module = getattr(self, name)
            if module is None:
                continue
            if id(module) not in written:
                module.save(root / filename)
                written[id(module)] = filename
            files[name] = written[id(module)]
        payload = {"files": files, "hierarchy": dataclasses.asdict(self.hierarchy), "siglip": self.siglip}
        tmp = root / (SYSTEM_FILE + ".tmp")
        tmp.write_text(json.dumps(payload, indent=2))
        shutil.move(tmp, root / SYSTEM_FILE)
        return root

    @classmethod
    def load(cls, root: str | Path | None = None) -> PhysiFlowSystem:
        """A system saved by :meth:`save`; without ``root``, the shipped one
        (:data:`physiflow.checkpoints.SHIPPED_SYSTEM`). A damaged or incomplete folder (broken ``system.json``,
        a missing brain file, a brain whose sizes disagree with the hierarchy) raises a ``ValueError`` naming
        the file."""
        from physiflow.checkpoints import SHIPPED_SYSTEM

        root = Path(root) if root is not None else SHIPPED_SYSTEM
        if not (root / SYSTEM_FILE).is_file():
            raise FileNotFoundError(f"no trained system at {root} (missing {SYSTEM_FILE}); run "
                                    "examples/quickstart.py or examples/train_system.py first")
        source = root / SYSTEM_FILE
        payload = read_json(source, what="the system's index")
        if not isinstance(payload, dict) or not isinstance(payload.get("files"), dict) or "hierarchy" not in payload:
            raise ValueError(f"{source}: incomplete system index: it needs 'files' (brain -> file) and 'hierarchy'")
        files = payload["files"]
        unknown = sorted(set(files) - set(_LOADERS))
        if unknown:
            raise ValueError(f"{source}: unknown brains {unknown}; known: {sorted(_LOADERS)}")
        absent = sorted(f"{name}: {filename}" for name, filename in files.items() if not (root / filename).is_file())
        if absent:
            raise ValueError(f"{source}: brain files missing from {root}: {absent}")
        loaded, brains = {}, {}  # a file that two names share (a variant's brain that is the system's) loads once
        for name, filename in files.items():
            if filename not in loaded:
                loaded[filename] = _LOADERS[name](root / filename)
            brains[name] = loaded[filename]
        hierarchy = config_from_dict(HierarchyConfig, payload["hierarchy"], source=source)
        _check_brains_match(brains, hierarchy, source)
        return cls(**brains, hierarchy=hierarchy, siglip=payload.get("siglip"))


_LOADERS = {"intent": IntentCVAE.load, "tracker": MotionTracker.load, "flow": MotionFlowMatcher.load,
            "flow_no_stage4": MotionFlowMatcher.load, "leverb": LatentVerbPolicy.load,
            "intent_no_curriculum": IntentCVAE.load, "flow_no_curriculum": MotionFlowMatcher.load,
            "readout": TaskReadout.load, "readout_no_curriculum": TaskReadout.load, "pointer": GoalPointer.load}
"""How each brain of a system folder loads (by its ``system.json`` name)."""


def _check_readouts(intent: IntentCVAE, readout: TaskReadout | None, intent_no_curriculum: IntentCVAE | None,
                    readout_no_curriculum: TaskReadout | None) -> None:
    """Refuse readouts that do not fit their intents: a system with a readout reads the ``no_curriculum`` intent
    through its own readout (a readout is fitted on one intent), a system without one has none."""
    if (readout is None) != (readout_no_curriculum is None) and intent_no_curriculum is not None:
        raise ValueError("a system with a readout and an intent_no_curriculum needs readout_no_curriculum (a readout "
                         "is fitted on one intent), and one without a readout takes none")
    if readout_no_curriculum is not None and intent_no_curriculum is None:
        raise ValueError("readout_no_curriculum reads intent_no_curriculum, which this system does not have")
    for name, module, cvae in (("readout", readout, intent), ("readout_no_curriculum", readout_no_curriculum,
                                                               intent_no_curriculum)):
        if module is not None and module.config.intent_dim != module.config.width_of(cvae):
            raise ValueError(f"{name} reads {module.config.intent_dim} numbers of the intent's "
                             f"{list(module.config.inputs)}, which are {module.config.width_of(cvae)}")


def _check_brains_match(brains: dict, hierarchy: HierarchyConfig, source: Path) -> None:
    """Refuse brains whose sizes disagree with the hierarchy that ``source`` (``system.json``) declares."""
    wrong = []
    for name, brain in brains.items():
        # the intent and the baseline read z_vl, the planner the readout's features; the pointer has no latent
        if name == "pointer" or (name in ("intent", "intent_no_curriculum", "leverb") and "readout" in brains):
            continue
        config = getattr(brain, "config", None)
        # a generator's plan is its 50 Hz chunk (chunk_frames); another brain's horizon is its own window
        generator = hasattr(config, "chunk_frames")
        sizes = [("latent_dim", "latent_dim")] + ([("horizon", "chunk_frames")] if generator else [])
        for field, attribute in sizes:
            value = getattr(config, attribute, None)
            if value is not None and value != getattr(hierarchy, field):
                wrong.append(f"{name}.{attribute} = {value} (system.json: {field} {getattr(hierarchy, field)})")
    if wrong:
        raise ValueError(f"{source}: brains that do not match the system's hierarchy: {wrong}")
