# %% [markdown]
# # Stage 2: the intent CVAE with its two-phase curriculum, Table I metrics and ablations
#
# Generates a small VLA dataset (kinematic replay in randomised scenes, ego + exo at `--image-size`), trains
# the `IntentCVAE` (tiny SigLIP towers built from configs by default; `--siglip ID_OR_DIR` loads real
# weights with `from_pretrained`) with `CVAECurriculumLoss`, and reports the nine Table I metrics on held-out
# episodes. `--ablations` trains the full model and the six ablations with the same seed and budget and
# writes the table (Markdown + CSV); `--latent-sweep` the appendix's latent-size sweep (table + plot).
#
# GPU-scale configuration: `--siglip google/siglip-base-patch16-224 --image-size 224 --episodes 5000
# --steps 20000 --batch 128`.

# %%
from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from physiflow.bench import latency_ms
from physiflow.data.vla_dataset import VLADatasetConfig, generate_vla_dataset
from physiflow.eval.intent_metrics import intent_metrics
from physiflow.modules.intent import IntentCVAE
from physiflow.modules.tokenizer import load_tokenizer
from physiflow.trainers.intent import prepare_samples, split_by_episode, train_intent

ABLATIONS = {"full": {}, "no PC": {"use_pc": False}, "no discriminator": {"use_disc": False},
             "no VL": {"use_vl": False}, "no LoRA": {"use_lora": False}, "text scale 0": {"text_scale": 0.0},
             "no curriculum": {"curriculum": False}}


# %%
def train(train_set: dict, args, *, model_kw: dict, loss_kw: dict, seed: int) -> IntentCVAE:
    return train_intent(train_set, steps=args.steps, batch_size=args.batch, image_size=args.image_size,
                        siglip=args.siglip, model_kw=model_kw, loss_kw=loss_kw, seed=seed, progress=False)


def write_table(rows: list[dict], path: Path) -> None:
    columns = list(rows[0])
    with path.with_suffix(".csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        writer.writerows(rows)
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(f"{r[c]:.4g}" if isinstance(r[c], float) else str(r[c]) for c in columns) + " |"
              for r in rows]
    path.with_suffix(".md").write_text("\n".join(lines) + "\n")


def prior_latency_ms(model: IntentCVAE, samples) -> float:
    """Mean milliseconds of one prior pass on the first sample (:func:`physiflow.bench.latency_ms`)."""
    one = samples[:1]
    return latency_ms(lambda: model.infer(one["pixels", "ego"], one["pixels", "exo"], one["input_ids"],
                                          one["attention_mask"]), 5, warmup=1)["mean"]


# %%
if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("outputs/cvae"))
    parser.add_argument("--episodes", type=int, default=27)
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--siglip", default=None, help="SigLIP model id or directory (default: tiny towers)")
    parser.add_argument("--ablations", action="store_true")
    parser.add_argument("--latent-sweep", action="store_true")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    dataset = generate_vla_dataset(args.out / "dataset", VLADatasetConfig(episodes=args.episodes, seed=args.seed,
                                                                          image_size=args.image_size))
    samples = prepare_samples(dataset, load_tokenizer(args.siglip))
    train_set, val_set = split_by_episode(samples, set(range(args.episodes - 9, args.episodes)))  # last 9 held out
    variants = ABLATIONS if args.ablations else {"full": {}}
    rows = []
    for name, switches in variants.items():
        model_kw = {k: v for k, v in switches.items() if k in ("use_lora", "text_scale")}
        loss_kw = {k: v for k, v in switches.items() if k not in model_kw}
        model = train(train_set, args, model_kw=model_kw, loss_kw=loss_kw, seed=args.seed)
        rows.append({"variant": name, **intent_metrics(model, val_set, gallery=train_set)})
        if name == "full":
            model.save(args.out / "intent_cvae.safetensors")
    write_table(rows, args.out / "table1")
    if args.latent_sweep:
        sweep = []
        for dim in (256, 512, 1024):
            model = train(train_set, args, model_kw={"latent_dim": dim}, loss_kw={}, seed=args.seed)
            metrics = intent_metrics(model, val_set, gallery=train_set)
            sweep.append({"latent_dim": dim, "recon_post": metrics["recon_post"], "recon_prior": metrics["recon_prior"],
                          "retrieval_top1": metrics["retrieval_top1"],
                          "parameters": sum(p.numel() for p in model.parameters()),
                          "prior_ms": prior_latency_ms(model, val_set)})
        write_table(sweep, args.out / "latent_sweep")
        fig, ax = plt.subplots(1, 2, figsize=(9, 3.5))
        dims = [r["latent_dim"] for r in sweep]
        ax[0].plot(dims, [r["recon_post"] for r in sweep], "o-", label="posterior")
        ax[0].plot(dims, [r["recon_prior"] for r in sweep], "o-", label="prior")
        ax[0].set(xscale="log", xlabel="latent dim", ylabel="recon error")
        ax[0].legend()
        ax[1].plot(dims, [r["retrieval_top1"] for r in sweep], "o-")
        ax[1].set(xscale="log", xlabel="latent dim", ylabel="retrieval top-1")
        fig.tight_layout()
        fig.savefig(args.out / "latent_sweep.png", dpi=120)
    print(json.dumps(rows, indent=2))
