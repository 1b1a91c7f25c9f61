# %% [markdown]
# # Stage 3 with data-parallel training: `torchrun` + `DistributedDataParallel`
#
#     torchrun --nproc_per_node 2 examples/train_flow_ddp.py --out outputs/flow_ddp            # CPU: gloo
#     torchrun --nproc_per_node 8 examples/train_flow_ddp.py --paper-scale --steps 100000      # GPUs: nccl
#
# Every rank builds the same synthesized motion-chunk data, fits the same normaliser and trains the flow
# model with `train_generator`, which wraps the loss in `DistributedDataParallel` inside a process group
# (each rank draws its own minibatches; DDP averages the gradients). Rank 0 saves the model; every rank
# writes a checksum of its weights to `OUT/rank{R}.json` so that one can check that the replicas agree.

# %%
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import torch
import torch.distributed as dist

from physiflow.data.motion_chunks import motion_chunk_dataset
from physiflow.losses.flow import FlowMatchingLoss
from physiflow.modules.flow import MotionFlowMatcher, MotionGeneratorConfig
from physiflow.motion import TASKS, synthesize
from physiflow.trainers.flow import train_generator

TINY = MotionGeneratorConfig(hidden_size=32, num_layers=1, num_heads=2, num_kv_heads=1, head_dim=16,
                             intermediate_size=64, time_embed_dim=16)

# %%
if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("outputs/flow_ddp"))
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--batch", type=int, default=64, help="per rank")
    parser.add_argument("--seeds", type=int, default=2, help="synthesized motions per task")
    parser.add_argument("--tiny", action="store_true", help="a tiny model (tests)")
    parser.add_argument("--paper-scale", action="store_true")
    args = parser.parse_args()
    device = torch.device(f"cuda:{os.environ.get('LOCAL_RANK', 0)}" if torch.cuda.is_available() else "cpu")
    dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    rank = dist.get_rank()
    torch.manual_seed(0)  # identical initial replicas (DDP also broadcasts rank 0's weights)
    config = TINY if args.tiny else (MotionGeneratorConfig.paper_scale() if args.paper_scale
                                     else MotionGeneratorConfig.compact())
    data = motion_chunk_dataset([synthesize(task, seed=s) for task in TASKS for s in range(args.seeds)], stride=2)
    flow = MotionFlowMatcher(config)
    flow.fit_normalizer(data)
    flow, data = flow.to(device), data.to(device)
    curve = train_generator(FlowMatchingLoss(flow), data, steps=args.steps, batch_size=args.batch, desc="flow ddp")
    args.out.mkdir(parents=True, exist_ok=True)
    checksum = float(sum(p.double().sum() for p in flow.parameters()))
    (args.out / f"rank{rank}.json").write_text(json.dumps({"rank": rank, "world_size": dist.get_world_size(),
                                                           "checksum": checksum, "final_loss": curve[-1]}))
    if rank == 0:
        flow.save(args.out / "flow.safetensors")
    dist.destroy_process_group()
