# %% [markdown]
# # How the intent's goal generalises with the number of scene layouts
#
# Trains the intent CVAE on the first N episodes (one layout each) of a VLA dataset for each N of `--layouts`,
# with the same steps, seed and settings, and scores each on fresh held-out episodes (seeds no training run uses,
# `physiflow.eval.intent`): `goal_probe_r2`, `progress_probe_r2`, `z_use_gap`, `pointer_error`. Writes
# `layout_curve.csv/.json` and `layout_curve.png` (R^2 against layouts, log scale); `--save` keeps each model.
#
#     python examples/intent_layout_curve.py --dataset outputs/vla_ego30 --layouts 150,300,600,1200 \
#         --steps 3000 --vision-tower keypoints --out outputs/layout_curve

# %%
from __future__ import annotations

import argparse
import csv
import json
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from physiflow.data.vla_dataset import VLADataset
from physiflow.eval.intent import held_out_sets
from physiflow.eval.intent_metrics import intent_metrics
from physiflow.modules.intent import VISION_TOWERS
from physiflow.modules.tokenizer import load_tokenizer
from physiflow.trainers.intent import OdometryNoise, ViewAugmentation, prepare_samples, train_intent
from physiflow.trainers.system import camera

FIGURES = ("goal_probe_r2", "progress_probe_r2", "z_use_gap", "pointer_error")


# %%
def layout_curve(dataset: VLADataset, layouts: list[int], args) -> list[dict]:
    tokenizer = load_tokenizer(None)
    samples = prepare_samples(dataset, tokenizer)
    views = dataset.scene_views
    probe, test = held_out_sets(args.held_out, views=views, tokenizer=tokenizer, episodes=args.test_episodes,
                                probe_episodes=args.probe_episodes, workers=args.workers)
    rows = []
    for n in layouts:
        if n > len(dataset.episodes):
            raise SystemExit(f"--layouts {n}: the dataset has only {len(dataset.episodes)} episodes")
        # the first n episodes: a slice, so that the views stay memory-mapped
        count = int((samples["episode"] <= dataset.episodes[n - 1]["episode"]).sum())
        model = train_intent(samples[:count], steps=args.steps, batch_size=args.batch, image_size=views["image_size"],
                             model_kw={"fusion_dim": args.fusion_dim, "vision_tower": args.vision_tower,
                                       "odometry": args.odometry,
                                       "ego_ground": args.ego_ground, **camera(dataset)},
                             loss_kw={"free_bits": 0.02, "goal": 1.0, "pointer": args.pointer_weight,
                                      "curriculum": args.curriculum}, seed=args.seed,
                             augmentation=ViewAugmentation(brightness=0.15),
                             odometry_noise=OdometryNoise(args.odometry_noise_xy, args.odometry_noise_heading,
                                                          args.odometry_noise_time))
        if args.save:
            model.save(args.out / f"intent_{n}_layouts.safetensors")
        metrics = intent_metrics(model, test, gallery=probe)
        rows.append({"layouts": n, "samples": count, **{k: metrics.get(k) for k in FIGURES}})
        print(json.dumps(rows[-1]))
    return rows


def plot(rows: list[dict], path: Path) -> None:
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for key in FIGURES[:2]:
        ax.plot([r["layouts"] for r in rows], [r[key] for r in rows], "o-", label=key)
    ax.axhline(0.8, color="grey", linestyle=":", label="target")
    ax.set(xscale="log", xlabel="training layouts (episodes)", ylabel="R$^2$ on fresh scenes")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# %%
if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--dataset", type=Path, required=True)
    parser.add_argument("--layouts", type=lambda s: [int(v) for v in s.split(",")], default=[150, 300, 600, 1200])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--fusion-dim", type=int, default=128)
    parser.add_argument("--vision-tower", choices=VISION_TOWERS, default="keypoints")
    parser.add_argument("--odometry", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--ego-ground", action="store_true",
                        help="IntentCVAEConfig.ego_ground: the ego keypoints' floor points through the known camera")
    parser.add_argument("--save", action="store_true", help="write each model to OUT/intent_<N>_layouts.safetensors")
    parser.add_argument("--pointer-weight", type=float, default=0.0, help="CurriculumWeights.pointer (keypoints)")
    parser.add_argument("--curriculum", action=argparse.BooleanOptionalAction, default=True,
                        help="CurriculumWeights.curriculum (--no-curriculum: every term from step 0, Table II's "
                             "ablation)")
    parser.add_argument("--odometry-noise-xy", type=float, default=0.0, help="OdometryNoise.xy (m)")
    parser.add_argument("--odometry-noise-heading", type=float, default=0.0, help="OdometryNoise.heading (rad)")
    parser.add_argument("--odometry-noise-time", type=float, default=0.0, help="OdometryNoise.time_scale")
    parser.add_argument("--probe-episodes", type=int, default=90)
    parser.add_argument("--test-episodes", type=int, default=45)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("outputs/layout_curve"))
    parser.add_argument("--held-out", type=Path, default=None,
                        help="cache of the held-out episodes (default: OUT; `eval intent --out` shares its layout)")
    args = parser.parse_args()
    args.held_out = args.held_out or args.out
    args.out.mkdir(parents=True, exist_ok=True)
    rows = layout_curve(VLADataset(args.dataset), args.layouts, args)
    with (args.out / "layout_curve.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    (args.out / "layout_curve.json").write_text(json.dumps({"command": vars(args) | {"out": str(args.out),
                                                                                    "dataset": str(args.dataset)},
                                                            "rows": rows}, indent=2, default=str))
    plot(rows, args.out / "layout_curve.png")
