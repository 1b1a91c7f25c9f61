"""Stage 2: train the intent CVAE on a generated VLA dataset with the two-phase curriculum."""

from __future__ import annotations

import torch
from tqdm import tqdm

from physiflow.collectors.vla_dataset import VLADataset
from physiflow.losses.intent import CurriculumWeights, CVAECurriculumLoss
from physiflow.modules.intent import IntentCVAE, IntentCVAEConfig, preprocess_images

TINY_TOWERS = {"vision_config": {"hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 2,
                                 "num_attention_heads": 2, "patch_size": 16},
               "text_config": {"hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 2,
                               "num_attention_heads": 2, "vocab_size": 128, "max_position_embeddings": 16}}


def prepare_samples(dataset: VLADataset, tokenizer, image_size: int) -> dict[str, torch.Tensor]:
    """Model inputs of every sample: images in [-1, 1], tokens, motion increments ``[N, H, 38]``."""
    data = dataset.data
    tokens = tokenizer(dataset.instructions)
    states = torch.cat([data["state_heading"][:, None], data["motion"]], dim=1)
    return {"ego": preprocess_images(data["pixels", "ego"].clone(), size=image_size, key="('pixels', 'ego')"),
            "exo": preprocess_images(data["pixels", "exo"].clone(), size=image_size, key="('pixels', 'exo')"),
            **tokens, "motion": states.diff(dim=1) * data["motion_mask"][..., None], "task_id": data["task_id"],
            "episode": data["episode"], "has_images": data["has_images"]}


def split_by_episode(samples: dict, val_episodes: set[int]) -> tuple[dict, dict]:
    """(training, validation) samples; validation = the samples of ``val_episodes``."""
    val = torch.tensor([int(e) in val_episodes for e in samples["episode"]])
    return ({k: v[~val] for k, v in samples.items()}, {k: v[val] for k, v in samples.items()})


def train_intent(samples: dict, *, steps: int, batch_size: int = 32, image_size: int = 64, siglip=None,
                 model_kw: dict | None = None, loss_kw: dict | None = None, seed: int = 0, lr: float = 3e-4,
                 progress: bool = True) -> IntentCVAE:
    """An :class:`IntentCVAE` (tiny towers unless ``siglip`` names real weights) trained ``steps`` AdamW steps;
    the curriculum's phase 1 and warm-up take a third of the steps each."""
    torch.manual_seed(seed)
    config = IntentCVAEConfig(image_size=image_size, **({} if siglip else TINY_TOWERS), **(model_kw or {}))
    model = IntentCVAE(config, pretrained=siglip)
    weights = CurriculumWeights(phase1_steps=steps // 3, warmup_steps=steps // 3, **(loss_kw or {}))
    loss = CVAECurriculumLoss(model, weights)
    loss.set_keys(ego="ego", exo="exo", motion="motion")
    optimizer = torch.optim.AdamW([p for p in loss.parameters() if p.requires_grad], lr=lr)
    n = len(samples["task_id"])
    generator = torch.Generator().manual_seed(seed)
    for _ in tqdm(range(steps), desc="intent CVAE", disable=not progress):
        idx = torch.randint(0, n, (batch_size,), generator=generator)
        out = loss({k: v[idx] for k, v in samples.items()})
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        optimizer.zero_grad()
        total.backward()
        optimizer.step()
        loss.step_schedule()
    return model.eval()


@torch.no_grad()
def prior_latents(model: IntentCVAE, samples: dict, *, batch_size: int = 256) -> torch.Tensor:
    """The prior mean ``z_vl [N, D]`` of every sample (what the flow model is conditioned on at inference)."""
    out = []
    for start in range(0, len(samples["task_id"]), batch_size):
        part = {k: v[start : start + batch_size] for k, v in samples.items()}
        feature, _ = model.encode(part["ego"], part["exo"], part["input_ids"], part["attention_mask"],
                                  part["has_images"])
        out.append(model.prior(feature)[0])
    return torch.cat(out)
