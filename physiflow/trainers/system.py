"""The four training stages end to end, at a configurable scale (CPU-minutes by default).

1. motion tracker — the shipped student (``physiflow/checkpoints``) or a given checkpoint (train one with
   ``examples/train_tracker.py``);
2. intent CVAE — a VLA dataset is generated (kinematic replay in randomised scenes) and the CVAE trained
   with the two-phase curriculum;
3. flow matching — on the dataset's motion windows, conditioned on the CVAE prior's ``z_vl``;
4. physics-aware fine-tuning — the flow model through the frozen tracker;

plus the LeVERB-style baseline by DAgger in the scenes. Returns a :class:`PhysiFlowSystem`.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.record.loggers.csv import CSVLogger

from physiflow.checkpoints import SHIPPED_STUDENT
from physiflow.collectors.tracker_rollouts import collect_tracker_rollouts
from physiflow.data.vla_dataset import VLADataset, VLADatasetConfig, generate_vla_dataset
from physiflow.envs import make_env
from physiflow.losses.flow import FlowMatchingLoss, StateNoise, perturbed_samples
from physiflow.losses.physics import PhysicsAwareFinetuneLoss
from physiflow.modules.flow import MotionFlowMatcher, MotionGeneratorConfig
from physiflow.modules.hierarchy import hierarchical_env
from physiflow.modules.intent import IntentCVAE
from physiflow.modules.leverb import LatentVerbConfig, LatentVerbPolicy
from physiflow.modules.system import PhysiFlowSystem
from physiflow.modules.tokenizer import load_tokenizer
from physiflow.modules.tracker import MotionTracker
from physiflow.motion.synth import SynthesizedMotion
from physiflow.motion.tasks import NUM_TASKS
from physiflow.trainers.flow import train_generator
from physiflow.trainers.intent import (
    OdometryNoise,
    ViewAugmentation,
    prepare_samples,
    prior_and_posterior_latents,
    prior_latents,
    train_intent,
)
from physiflow.trainers.leverb import train_latent_verb_dagger


@dataclass
class SystemTrainingConfig:
    """Budgets of the four stages and the baseline (defaults: minutes on a 2-core CPU)."""

    episodes: int = 27  # VLA episodes (3 per task)
    image_size: int = 64
    dataset_workers: int = 2  # processes generating VLA episodes
    dataset: str | None = None  # an existing VLA dataset folder to train on (None: generate one under the output)
    siglip: str | None = None  # SigLIP id or directory; None = tiny towers built from configs
    intent_steps: int = 300
    intent_batch_size: int = 32
    intent_fusion_dim: int = 256
    intent_vision_pool: int = 1  # pool the patch grid before fusion (IntentCVAEConfig.vision_pool)
    intent_odometry: bool = True  # the intent reads the robot's odometry (IntentCVAEConfig.odometry; False: paper)
    intent_vision_tower: str = "siglip"  # IntentCVAEConfig.vision_tower: "siglip" (the paper's) or "keypoints"
    intent_ego_ground: bool = False  # IntentCVAEConfig.ego_ground: the ego keypoints' floor points (keypoints only)
    free_bits: float = 0.0  # CurriculumWeights.free_bits
    goal_weight: float = 0.0  # CurriculumWeights.goal
    pointer_weight: float = 0.0  # CurriculumWeights.pointer (the keypoint tower's ego keypoint on the named object)
    odometry_noise_xy: float = 0.0  # OdometryNoise of stage 2 (m, rad, time scale; all 0: off)
    odometry_noise_heading: float = 0.0
    odometry_noise_time: float = 0.0
    augment_shift_px: int = 0  # ViewAugmentation of the CVAE's training views (0 and 0.0: off)
    augment_brightness: float = 0.0
    flow_steps: int = 600
    flow_context_frames: int = 0  # MotionGeneratorConfig.context_frames (0: the paper's [z_vl, s_t, m] tokens)
    flow_context_dropout: float = 0.0  # MotionChunkLoss.context_dropout of stage 3 (context_frames > 0 only)
    flow_frame_stride: int = 1  # MotionGeneratorConfig.frame_stride (1: the paper's consecutive frames; 5: 1 s planned)
    flow_latent_dropout: float = 0.0  # MotionChunkLoss.latent_dropout of stage 3 (the null latent guidance uses)
    flow_guidance: float = 1.0  # MotionGeneratorConfig.guidance_scale (1: the conditional model alone)
    flow_latent_noise: float = 0.0  # MotionChunkLoss.latent_noise of stage 3 (std, the latent's units; 0: off)
    flow_latent_on_motion: bool = False  # MotionGeneratorConfig.latent_on_motion (False: the paper's latent token only)
    flow_skip_still_start: bool = False  # motion_chunk_dataset(skip_still_start=...) of the oracle flow stage
    flow_latents: str = "posterior"  # stage 3's z_vl: "prior", "posterior" (of the true future) or "mix" (FLOW_LATENTS)
    flow_noise_joints: float = 0.02  # StateNoise of stages 3 and 4 (rad, m, rad; all 0 = off, the paper's)
    flow_noise_height: float = 0.01
    flow_noise_tilt: float = 0.02
    flow_noise_fraction: float = 0.5  # share of samples perturbed
    finetune_steps: int = 40
    finetune_episodes: int = 0  # dataset episodes the tracker runs for stage 4's samples (0 = every one)
    finetune_tracking_weight: float = 1.0  # PhysicsAwareFinetuneLoss.tracking_weight: the tracker's action error
    # against the flow-matching term (weight 1)
    leverb_iterations: int = 3
    leverb_frames: int = 600  # frames collected per DAgger iteration
    batch_size: int = 32
    paper_scale_flow: bool = False
    tracker: str | None = None  # tracker checkpoint; None = the shipped student
    intent: str | None = None  # a trained IntentCVAE checkpoint to reuse (stage 2's training is skipped)
    flow: str | None = None  # a flow model before stage 4 to reuse (stage 3's training is skipped; stage 4 runs)
    leverb: str | None = None  # a trained LatentVerbPolicy checkpoint to reuse (its DAgger is skipped)
    no_curriculum_ablation: bool = False  # also train stages 2-4 with the CVAE curriculum off (Table II ablation)
    seed: int = 0

    def __post_init__(self):
        if self.flow_latents not in FLOW_LATENTS:
            raise ValueError(f"flow_latents must be one of {list(FLOW_LATENTS)}, got {self.flow_latents!r}")
        if self.finetune_episodes < 0:
            raise ValueError(f"finetune_episodes must be >= 0 (0 = every episode), got {self.finetune_episodes}")
        if not self.finetune_tracking_weight >= 0:
            raise ValueError(f"finetune_tracking_weight must be >= 0, got {self.finetune_tracking_weight}")
        if self.flow_frame_stride > 1 and self.finetune_steps > 0:
            raise ValueError(f"flow_frame_stride={self.flow_frame_stride} needs finetune_steps=0: stage 4's tracking "
                             "loss is built for consecutive frames (flow_frame_stride=1)")
        if not 0.0 <= self.flow_latent_dropout <= 1.0:
            raise ValueError(f"flow_latent_dropout must be in [0, 1], got {self.flow_latent_dropout}")
        if self.flow_guidance < 0:
            raise ValueError(f"flow_guidance must be >= 0 (1: no guidance), got {self.flow_guidance}")
        self.state_noise()  # validates the noise fields

    def state_noise(self) -> StateNoise:
        """The conditioning-state perturbation of stages 3 and 4."""
        return StateNoise(joints=self.flow_noise_joints, height=self.flow_noise_height, tilt=self.flow_noise_tilt,
                          fraction=self.flow_noise_fraction)


FLOW_LATENTS = ("prior", "posterior", "mix")
"""What stage 3 conditions the flow on: the CVAE prior's mean (what inference has), the posterior's mean given the
true future (a latent that decides the motion), or each sample's one or the other at random."""


def system_training_parser(description: str | None = None) -> argparse.ArgumentParser:
    """The command line of ``examples/train_system.py``: ``--out`` and one flag per :class:`SystemTrainingConfig`
    field; booleans as ``--flag/--no-flag``, but a field named ``no_<x>`` as the single flag ``--no-<x>`` (which
    sets it), since argparse would read ``--no-<x>`` as the negation of ``--<x>``."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--out", type=Path, default=Path("outputs/system"))
    for field in dataclasses.fields(SystemTrainingConfig):
        flag = "--" + field.name.replace("_", "-")
        if field.type in ("bool", bool) and field.name.startswith("no_"):
            parser.add_argument(flag, action="store_const", const=not field.default, default=field.default)
        elif field.type in ("bool", bool):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=field.default)
        else:
            kind = {"int": int, "float": float}.get(str(field.type), str)
            parser.add_argument(flag, type=kind, default=field.default)
    return parser


def stage3_latents(intent: IntentCVAE, samples: TensorDictBase, which: str, *, seed: int = 0) -> torch.Tensor:
    """``z_vl [N, D]`` of every sample for stage 3 (see :data:`FLOW_LATENTS`)."""
    if which == "prior":
        return prior_latents(intent, samples).detach()
    prior, posterior = prior_and_posterior_latents(intent, samples)
    return choose_latents(which, prior, posterior, seed=seed)


def choose_latents(which: str, prior: torch.Tensor, posterior: torch.Tensor, *, seed: int = 0) -> torch.Tensor:
    """Stage 3's ``z_vl [N, D]`` from every sample's ``prior`` and ``posterior`` means (:data:`FLOW_LATENTS`;
    ``"mix"``: each sample's one or the other at random, drawn from ``seed``)."""
    if which not in FLOW_LATENTS:
        raise ValueError(f"which must be one of {list(FLOW_LATENTS)}, got {which!r}")
    if which != "mix":
        return {"prior": prior, "posterior": posterior}[which].detach()
    pick = torch.rand(len(prior), generator=torch.Generator().manual_seed(seed)) < 0.5
    return torch.where(pick[:, None], posterior, prior).detach()


def flow_dataset(dataset: VLADataset, z: torch.Tensor, *, context_frames: int = 0, frame_stride: int = 1) -> TensorDict:
    """Stage-3 samples ``(z_vl, state (heading), motion [H, 38], motion_mask, task_id)`` of a VLA dataset, and
    with ``context_frames = K > 0`` the frames before each state, ``previous [K, 38]``
    (:meth:`VLADataset.previous_frames`). With ``frame_stride = k > 1`` the motion is the frames ``k, 2k, ...,
    Hk`` after each state (:meth:`VLADataset.motion_tokens`), a strided generator's tokens."""
    data = dataset.data
    motion, mask = dataset.motion_tokens(frame_stride)
    out = TensorDict({"z_vl": z.detach(), "state": data["state_heading"].clone(), "motion": motion,
                      "motion_mask": mask, "task_id": data["task_id"].clone()}, batch_size=[len(z)])
    return out.set("previous", dataset.previous_frames(context_frames)) if context_frames else out


def stage4_samples(tracker: MotionTracker, dataset: VLADataset, z: torch.Tensor, *, episodes: int = 0,
                   context_frames: int = 0) -> TensorDict:
    """Stage 4's samples on the dataset's own episodes: the tracker run in physics on each episode's motion
    (the first ``episodes`` of them, 0 = all), every recorded sample carrying the latent ``z [N, D]`` of the
    dataset sample at the same episode and frame (per-sample latents, as stage 3 trained on) and, with
    ``context_frames > 0``, that sample's frames before its state (``previous``)."""
    chosen = dataset.episodes[: episodes or None]
    motions = [SynthesizedMotion(dataset.episode_motion(e["episode"]), e["instruction"], dict(e["metadata"]))
               for e in chosen]
    rollouts = collect_tracker_rollouts(tracker, motions, latents=torch.zeros(NUM_TASKS, z.shape[-1]))
    data = dataset.data
    row = {(int(e), int(f)): i for i, (e, f) in enumerate(zip(data["episode"].tolist(), data["frame"].tolist(),
                                                                strict=True))}
    index = [row[(chosen[m]["episode"], f)] for m, f in zip(rollouts["motion_index"].tolist(),
                                                             rollouts["frame"].tolist(), strict=True)]
    index = torch.as_tensor(index)
    rollouts.set("z_vl", z[index].detach())
    return rollouts.set("previous", dataset.previous_frames(context_frames)[index]) if context_frames else rollouts


def train_flow_stage(data: TensorDict, config, logger, suffix: str = "") -> tuple[MotionFlowMatcher, list]:
    """Stage 3: a new flow model trained on ``data`` (:func:`flow_dataset`, or any motion-chunk data: the model's
    latent width is that of ``data["z_vl"]``); ``(the model, its loss curve)``."""
    sizes = MotionGeneratorConfig.paper_scale() if config.paper_scale_flow else MotionGeneratorConfig.compact()
    flow = MotionFlowMatcher(dataclasses.replace(sizes, latent_dim=data["z_vl"].shape[-1],
                                                 context_frames=config.flow_context_frames,
                                                 frame_stride=config.flow_frame_stride,
                                                 guidance_scale=config.flow_guidance,
                                                 latent_on_motion=config.flow_latent_on_motion))
    noise = config.state_noise()
    flow.fit_normalizer(perturbed_samples(data, noise, seed=config.seed) if noise.enabled else data)
    loss = FlowMatchingLoss(flow, state_noise=noise, context_dropout=config.flow_context_dropout,
                            latent_dropout=config.flow_latent_dropout, latent_noise=config.flow_latent_noise)
    curve = train_generator(loss, data, steps=config.flow_steps, batch_size=config.batch_size, seed=config.seed,
                            logger=logger, desc=f"flow{suffix}")
    return flow, curve


def train_stage4(flow: MotionFlowMatcher, tracker: MotionTracker, samples: TensorDict, config, logger):
    """Physics-aware fine-tuning of ``flow`` (in place) through the frozen student tracker on ``samples``
    (:func:`stage4_samples`)."""
    loss = PhysicsAwareFinetuneLoss(flow, tracker, state_noise=config.state_noise(),
                                    tracking_weight=config.finetune_tracking_weight)
    return train_generator(loss, samples, steps=config.finetune_steps, batch_size=config.batch_size, lr=1e-4,
                           logger=logger, parameters=list(flow.parameters()), desc="stage4")


def train_leverb(system: PhysiFlowSystem, config: SystemTrainingConfig) -> tuple[LatentVerbPolicy, list[dict]]:
    """The LeVERB-style baseline by DAgger from the ground-truth-motion tracker in the scenes: ``(the trained
    policy, the DAgger history)``; ``system`` is left as it is. The baseline reads the intent's ``z_vl``, also in a
    system whose planner reads a task readout."""
    expert_cfg = dataclasses.replace(system.hierarchy, state_root="expert")  # the memory the readout keeps
    expert = system.policy("ground_truth_motion", "physics", hierarchy=expert_cfg, action_key="expert_action")
    net = LatentVerbPolicy(LatentVerbConfig(latent_dim=system.intent.config.latent_dim))
    with_learner = copy.copy(system)  # the same brains plus the learner, to build its policy
    with_learner.leverb = net
    learner = with_learner.policy("leverb", "physics")
    env = hierarchical_env(make_env("scene", num_envs=2, from_pixels=True, **system.scene_views,
                                    mode="physics", seed=config.seed + 500, pd_gains=system.tracker.config.pd_gains),
                           expert, learner)
    history = train_latent_verb_dagger(env, expert, learner, net, iterations=config.leverb_iterations,
                                       frames_per_iteration=config.leverb_frames, seed=config.seed)
    return net.eval(), history


class StageClock:
    """Wall-clock seconds of each stage (:attr:`seconds`, in the order the stages end)."""

    def __init__(self):
        self.seconds: dict[str, float] = {}
        self._start = time.perf_counter()

    def lap(self, name: str) -> None:
        """Record the seconds since the last lap (or the start) as stage ``name``."""
        now = time.perf_counter()
        self.seconds[name] = round(now - self._start, 1)
        self._start = now


def camera(dataset: VLADataset) -> dict:
    """The ego camera of ``dataset``'s views, as :class:`IntentCVAEConfig` fields."""
    return {k: v for k, v in dataset.scene_views.items() if k != "image_size"}


def train_stages_2_to_4(samples: TensorDictBase, dataset: VLADataset, tracker: MotionTracker,
                        config: SystemTrainingConfig, logger, clock: StageClock, *, suffix: str = "",
                        curriculum: bool = True):
    """Stages 2-4 on prepared samples: ``(intent, flow after stage 4, flow before stage 4, curves)``, where
    ``curves`` holds the loss curves of stages 3 and 4 (``flow_curve<suffix>``, ``stage4_curve<suffix>``)."""
    if config.intent is not None and curriculum:
        intent = IntentCVAE.load(config.intent)
    else:
        loss_kw = {"free_bits": config.free_bits, "goal": config.goal_weight, "pointer": config.pointer_weight,
                   "curriculum": curriculum}
        intent = train_intent(samples, steps=config.intent_steps, batch_size=config.intent_batch_size,
                              image_size=config.image_size, siglip=config.siglip, seed=config.seed, loss_kw=loss_kw,
                              model_kw={"fusion_dim": config.intent_fusion_dim,
                                        "vision_pool": config.intent_vision_pool, "odometry": config.intent_odometry,
                                        "vision_tower": config.intent_vision_tower,
                                        "ego_ground": config.intent_ego_ground,
                                        **camera(dataset)}, logger=logger,
                              augmentation=ViewAugmentation(config.augment_shift_px, config.augment_brightness),
                              odometry_noise=OdometryNoise(config.odometry_noise_xy, config.odometry_noise_heading,
                                                           config.odometry_noise_time))
    clock.lap(f"stage2_intent{suffix}")
    z = stage3_latents(intent, samples, config.flow_latents, seed=config.seed)
    curves = {}
    if config.flow is not None and curriculum:
        flow = MotionFlowMatcher.load(config.flow)
    else:
        data = flow_dataset(dataset, z, context_frames=config.flow_context_frames,
                            frame_stride=config.flow_frame_stride)
        flow, curves[f"flow_curve{suffix}"] = train_flow_stage(data, config, logger, suffix)
    clock.lap(f"stage3_flow{suffix}")
    flow_no_stage4 = copy.deepcopy(flow)
    if config.finetune_steps > 0:  # (0: no stage 4, and no tracker rollouts for it)
        stage4 = stage4_samples(tracker, dataset, z, episodes=config.finetune_episodes,
                                context_frames=flow.config.context_frames)
        curves[f"stage4_curve{suffix}"] = train_stage4(flow, tracker, stage4, config, logger)
    clock.lap(f"stage4_finetune{suffix}")
    return intent, flow.eval(), flow_no_stage4.eval(), curves


def train_system(out: str | Path, config: SystemTrainingConfig | None = None) -> tuple[PhysiFlowSystem, dict]:
    """Run the stages into ``out`` (dataset, logs, the saved system); returns the system and a report."""
    config = config or SystemTrainingConfig()
    out = Path(out)
    logger = CSVLogger(exp_name="system", log_dir=str(out / "logs"))
    clock = StageClock()
    report: dict = {"seconds": clock.seconds}
    tracker = MotionTracker.load(config.tracker or SHIPPED_STUDENT)
    clock.lap("stage1_tracker_load")
    dataset = VLADataset(config.dataset) if config.dataset else generate_vla_dataset(
        out / "dataset", VLADatasetConfig(episodes=config.episodes, seed=config.seed, image_size=config.image_size),
        workers=config.dataset_workers)
    if dataset.scene_views["image_size"] != config.image_size:
        raise ValueError(f"dataset {dataset.root} has {dataset.scene_views['image_size']} px views, the config "
                         f"asks for image_size={config.image_size}")
    samples = prepare_samples(dataset, load_tokenizer(config.siglip))
    clock.lap("stage2_dataset")
    intent, flow, flow_no_stage4, curves = train_stages_2_to_4(samples, dataset, tracker, config, logger, clock)
    report.update(curves)
    ablation = {}
    if config.no_curriculum_ablation:
        intent_nc, flow_nc, _, curves = train_stages_2_to_4(samples, dataset, tracker, config, logger, clock,
                                                            suffix="_no_curriculum", curriculum=False)
        report.update(curves)
        ablation = {"intent_no_curriculum": intent_nc, "flow_no_curriculum": flow_nc}
    system = PhysiFlowSystem(intent=intent, tracker=tracker, flow=flow, flow_no_stage4=flow_no_stage4,
                             siglip=config.siglip, **ablation)
    if config.leverb is not None:
        system.leverb = LatentVerbPolicy.load(config.leverb)
    elif config.leverb_iterations > 0:
        system.leverb, report["leverb_dagger"] = train_leverb(system, config)
        clock.lap("leverb_dagger")
    system.save(out / "system")
    report["samples"] = len(dataset)
    return system, report


def plot_training(report: dict, path: str | Path) -> None:
    """Learning curves of stages 3-4 and the DAgger iterations of the baseline, as one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(9, 3.5))
    # no stage-3 curve for a reused flow, no stage-4 curve with finetune_steps=0
    flow, stage4 = report.get("flow_curve", []), report.get("stage4_curve", [])
    ax[0].plot(flow, label="stage 3: flow matching")
    ax[0].plot(range(len(flow), len(flow) + len(stage4)), stage4, label="stage 4: flow + tracking")
    ax[0].set(xlabel="step", ylabel="loss", yscale="log")
    ax[0].legend()
    dagger = report.get("leverb_dagger", [])
    ax[1].plot([d["iteration"] for d in dagger], [d["mse"] for d in dagger], "o-")
    ax[1].set(xlabel="DAgger iteration", ylabel="action MSE", title="LeVERB-style baseline")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
