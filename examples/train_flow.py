# %% [markdown]
# # Stages 3 and 4: latent-conditioned flow matching, then physics-aware fine-tuning
#
# Trains the compact `MotionFlowMatcher` (Gemma decoder, bidirectional) on synthesized task motions,
# samples 10-frame chunks and plays them through the hierarchy (`rollout_chunks`), then fine-tunes it through the frozen
# student tracker (`PhysicsAwareFinetuneLoss`). Until the intent CVAE exists, z_vl is a fixed code per
# task (`physiflow.data.motion_chunks.task_latents`). `--baselines` also trains the DDPM and
# autoregressive generators on the same data with the same backbone. The flow model's noise is the rank-4
# data prior by default; `--white-noise` trains the paper's (white noise).
#
# GPU-scale configuration: `--paper-scale --steps 200000 --batch 256` (pi0-style ~300M action expert).
#
#     python examples/train_flow.py --out outputs/flow --steps 2000

# %%
from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import torch
from torchrl.record.loggers.csv import CSVLogger

from physiflow.bench.flow import smoothness
from physiflow.checkpoints import SHIPPED_STUDENT
from physiflow.collectors.tracker_rollouts import collect_tracker_rollouts
from physiflow.data.motion_chunks import motion_chunk_dataset
from physiflow.losses.flow import AutoregressiveLoss, DDPMLoss, FlowMatchingLoss
from physiflow.losses.physics import PhysicsAwareFinetuneLoss
from physiflow.modules.flow import MotionAutoregressive, MotionDDPM, MotionFlowMatcher, MotionGeneratorConfig
from physiflow.modules.hierarchy import rollout_chunks
from physiflow.modules.tracker import MotionTracker
from physiflow.motion import TASKS, synthesize
from physiflow.trainers.flow import train_generator


# %%
def stage3(args, logger):
    motions = [synthesize(task, seed=s) for task in TASKS for s in range(args.seeds)]
    data = motion_chunk_dataset(motions, stride=2)
    config = MotionGeneratorConfig.paper_scale() if args.paper_scale else MotionGeneratorConfig.compact()
    config = dataclasses.replace(config, noise_prior_rank=args.noise_prior_rank)
    flow = MotionFlowMatcher(config.with_white_noise() if args.white_noise else config)
    flow.fit_normalizer(data)
    curves = {"flow matching": train_generator(FlowMatchingLoss(flow), data, steps=args.steps, batch_size=args.batch,
                                               logger=logger, desc="flow")}
    if args.baselines:
        for name, model, loss in (("ddpm", MotionDDPM(config), DDPMLoss), ("ar", MotionAutoregressive(config),
                                                                            AutoregressiveLoss)):
            model.fit_normalizer(data)
            curves[name] = train_generator(loss(model), data, steps=args.steps, batch_size=args.batch,
                                           logger=logger, desc=name)
    return flow, data, curves


# %%
def stage4(flow, args, logger):
    if not args.tracker.is_file():
        print(f"no tracker checkpoint at {args.tracker}: stage 4 skipped")
        return None
    tracker = MotionTracker.load(args.tracker)
    motions = [synthesize(task, seed=100 + s) for task in TASKS for s in range(2)]
    data = collect_tracker_rollouts(tracker, motions)
    loss = PhysicsAwareFinetuneLoss(flow, tracker)
    return train_generator(loss, data, steps=args.finetune_steps, batch_size=args.batch, lr=1e-4, logger=logger,
                           parameters=list(flow.parameters()), desc="stage4")


# %%
if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("outputs/flow"))
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--finetune-steps", type=int, default=200)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--seeds", type=int, default=4)
    parser.add_argument("--baselines", action="store_true")
    parser.add_argument("--paper-scale", action="store_true")
    parser.add_argument("--noise-prior-rank", type=int, default=MotionGeneratorConfig.noise_prior_rank,
                        help="rank of flow matching's data noise prior (default %(default)s)")
    parser.add_argument("--white-noise", action="store_true", help="flow matching with the paper's white noise")
    parser.add_argument("--tracker", type=Path, default=SHIPPED_STUDENT)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    logger = CSVLogger(exp_name="flow", log_dir=str(args.out / "logs"))
    flow, data, curves = stage3(args, logger)
    stage4_curve = stage4(flow, args, logger)
    if stage4_curve is not None:
        curves["stage 4 (flow + tracking)"] = stage4_curve
    flow.save(args.out / "flow.safetensors")
    # sample chunks and play them through the executor from held-out starts
    held_out = [synthesize(task, seed=1000) for task in TASKS]
    start = torch.tensor(np.stack([m.clip.state[0] for m in held_out]), dtype=torch.float32)
    z = data["z_vl"][[int((data["task_id"] == i).nonzero()[0]) for i in range(len(TASKS))]]
    with torch.no_grad():
        rollout = rollout_chunks(flow.sample, start, z, chunks=20)
    summary = {"smoothness": smoothness(rollout[..., 9:].numpy()),
               "final_losses": {k: v[-1] for k, v in curves.items()}}
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, curve in curves.items():
        ax.plot(curve, label=name)
    ax.set(xlabel="step", ylabel="loss", yscale="log", title="motion generators")
    ax.legend()
    fig.savefig(args.out / "learning_curves.png", dpi=120)
    print(json.dumps(summary, indent=2))
