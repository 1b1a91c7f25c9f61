"""``cvae`` benchmark: prior-path latency (two views + text, B=1) for tiny and ViT-B/16 SigLIP configs,
and training steps/s of the tiny config. Towers are built from configs (random weights: the timing does
not depend on them)."""

from __future__ import annotations

import argparse
import time

import torch
from tensordict import TensorDict

from physiflow.bench import BenchResult, latency_ms, positive_int, register
from physiflow.losses.intent import CVAECurriculumLoss
from physiflow.modules.intent import IntentCVAE, IntentCVAEConfig
from physiflow.trainers.intent import curriculum_step

TINY = {"vision_config": {"hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 2,
                          "num_attention_heads": 2, "patch_size": 16},
        "text_config": {"hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 2, "num_attention_heads": 2,
                        "vocab_size": 1000, "max_position_embeddings": 16},
        "fusion_dim": 128, "image_size": 64}
VIT_B16 = {"vision_config": {"hidden_size": 768, "intermediate_size": 3072, "num_hidden_layers": 12,
                             "num_attention_heads": 12, "patch_size": 16},
           "text_config": {"hidden_size": 768, "intermediate_size": 3072, "num_hidden_layers": 12,
                           "num_attention_heads": 12, "vocab_size": 32000, "max_position_embeddings": 64},
           "image_size": 224}


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--repeats", type=positive_int, default=10)
    parser.add_argument("--train-steps", type=positive_int, default=20)


def _prior_ms(model: IntentCVAE, repeats: int, text_len: int = 16) -> float:
    size = model.config.image_size
    ego, exo = torch.randn(1, 3, size, size), torch.randn(1, 3, size, size)
    ids, mask = torch.randint(1, 100, (1, text_len)), torch.ones(1, text_len, dtype=torch.long)
    return latency_ms(lambda: model.infer(ego, exo, ids, mask), repeats, warmup=1)["p50"]


def _train_steps_per_s(model: IntentCVAE, steps: int, batch: int = 16) -> float:
    size = model.config.image_size
    data = TensorDict({"pixels": {"ego": torch.randn(batch, 3, size, size), "exo": torch.randn(batch, 3, size, size)},
                       "input_ids": torch.randint(1, 100, (batch, 12)), "attention_mask": torch.ones(batch, 12).long(),
                       "motion_increments": torch.randn(batch, 10, 38), "task_id": torch.randint(0, 9, (batch,)),
                       "has_images": torch.ones(batch, dtype=torch.bool)}, [batch])
    loss = CVAECurriculumLoss(model)
    optimizer = torch.optim.AdamW([p for p in loss.parameters() if p.requires_grad], lr=1e-4)
    start = time.perf_counter()
    for _ in range(steps):
        curriculum_step(loss, optimizer, data)
    return steps / (time.perf_counter() - start)


@register("cvae", _add_arguments)
def run(args: argparse.Namespace) -> BenchResult:
    """Intent-CVAE prior latency (tiny and SigLIP ViT-B/16 configs, B=1) and tiny training steps/s."""
    torch.set_num_threads(1)
    tiny = IntentCVAE(IntentCVAEConfig(**TINY)).eval()
    prior_tiny = _prior_ms(tiny, args.repeats)
    train = _train_steps_per_s(IntentCVAE(IntentCVAEConfig(**TINY)), args.train_steps)
    vitb = IntentCVAE(IntentCVAEConfig(**VIT_B16)).eval()
    prior_vitb = _prior_ms(vitb, max(3, args.repeats // 3))
    figures = {"prior_ms_tiny": prior_tiny, "prior_ms_vitb16": prior_vitb, "train_steps_per_s_tiny": train,
               "parameters_vitb16": sum(p.numel() for p in vitb.parameters())}
    rows = [{"what": "prior path, tiny SigLIP (64 px), B=1", "figure": prior_tiny, "unit": "ms"},
            {"what": "prior path, SigLIP ViT-B/16 (224 px), B=1", "figure": prior_vitb, "unit": "ms"},
            {"what": "training, tiny config, batch 16", "figure": train, "unit": "steps/s"}]
    return BenchResult(figures=figures, rows=rows, notes=["1 thread; two views + a 16-token instruction"])
