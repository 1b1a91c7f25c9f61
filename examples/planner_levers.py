"""The planner's levers, measured on one intent: which latents stage 3 trains on, and motion context.

Each lever trains a fresh stage-3 flow model on the same VLA dataset and the same intent's latents (computed once
and cached under ``--out``), then runs ``python -m physiflow.eval planner``'s figures on the same held-out
episodes (:func:`physiflow.eval.planner.evaluate_planner`). A lever is ``LATENTS:CONTEXT[:STRIDE]`` (``prior:1``: the
prior's means, the frame before the state as a token; ``prior:0:5``: the paper's tokens 5 frames apart, 1 s
planned); ``--flows NAME=PATH`` adds trained flow models as rows.

    python examples/planner_levers.py --dataset outputs/vla_ego30 --intent INTENT.safetensors \
        --levers prior:1 mix:1 posterior:1 --flows baseline=FLOW.safetensors --out outputs/planner_levers

Writes ``levers.json`` (every row's figures and command) and ``levers.md`` under ``--out``; each flow model
as ``flow_<latents>_ctx<k>.safetensors``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from torchrl.record.loggers.csv import CSVLogger

from physiflow.checkpoints import SHIPPED_STUDENT
from physiflow.data.vla_dataset import VLADataset
from physiflow.eval.planner import PLANNER_SEED, evaluate_planner
from physiflow.modules.flow import MotionFlowMatcher
from physiflow.modules.intent import IntentCVAE
from physiflow.modules.system import PhysiFlowSystem
from physiflow.modules.tokenizer import load_tokenizer
from physiflow.modules.tracker import MotionTracker
from physiflow.trainers.intent import prepare_samples, prior_and_posterior_latents
from physiflow.trainers.system import (
    FLOW_LATENTS,
    SystemTrainingConfig,
    choose_latents,
    flow_dataset,
    train_flow_stage,
)

ROW_FIGURES = ("ceiling_prior", "ceiling_posterior", "ceiling_posterior_min", "z_sensitivity", "z_follow",
               "posterior_penetrating_frames", "posterior_max_stance_slide_m")


def parse_lever(text: str) -> tuple[str, int, int]:
    """``"prior:1"`` -> ``("prior", 1, 1)``, ``"prior:0:5"`` -> ``("prior", 0, 5)`` (latents, context frames,
    frame stride); a clear error naming the lever otherwise."""
    latents, context, *stride = text.split(":")
    if latents not in FLOW_LATENTS or context not in ("0", "1") or len(stride) > 1 or not all(
            k.isdigit() and int(k) >= 1 for k in stride):
        raise argparse.ArgumentTypeError(f"lever {text!r}: expected LATENTS:CONTEXT[:STRIDE] with LATENTS one of "
                                         f"{list(FLOW_LATENTS)}, CONTEXT 0 or 1 and STRIDE an integer >= 1")
    return latents, int(context), int(stride[0]) if stride else 1


def parse_flow(text: str) -> tuple[str, Path]:
    name, _, path = text.partition("=")
    if not name or not Path(path).is_file():
        raise argparse.ArgumentTypeError(f"--flows {text!r}: expected NAME=PATH of a saved flow model")
    return name, Path(path)


def cached_latents(intent: IntentCVAE, dataset: VLADataset, path: Path) -> tuple[torch.Tensor, torch.Tensor]:
    """``(prior, posterior)`` means ``[N, D]`` of every dataset sample, computed once and kept in ``path``."""
    if path.is_file():
        cached = load_file(path)
        if len(cached["prior"]) == len(dataset):
            return cached["prior"], cached["posterior"]
    prior, posterior = prior_and_posterior_latents(intent, prepare_samples(dataset, load_tokenizer(None)))
    save_file({"prior": prior.contiguous(), "posterior": posterior.contiguous()}, str(path))
    return prior, posterior


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", type=Path, required=True, help="VLA dataset folder (stage 3's samples)")
    parser.add_argument("--intent", type=Path, required=True, help="the intent CVAE whose latents the flows use")
    parser.add_argument("--levers", type=parse_lever, nargs="*", default=[("prior", 1, 1)],
                        help="LATENTS:CONTEXT[:STRIDE] (STRIDE: MotionGeneratorConfig.frame_stride, default 1)")
    parser.add_argument("--flows", type=parse_flow, nargs="*", default=[], help="NAME=PATH rows of trained flows")
    parser.add_argument("--context-dropout", type=float, default=0.0,
                        help="MotionChunkLoss.context_dropout of the levers with context (row names get _drop<p>)")
    parser.add_argument("--steps", type=int, default=6000)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--episodes", type=int, default=54, help="held-out episodes (the nine tasks in turn)")
    parser.add_argument("--seed", type=int, default=PLANNER_SEED, help="held-out dataset seed")
    parser.add_argument("--held-out", type=Path, default=None, help="where the held-out episodes are cached "
                        "(default: OUT/held_out; the planner evaluation's own folder reuses its episodes)")
    parser.add_argument("--out", type=Path, default=Path("outputs/planner_levers"))
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    intent, tracker = IntentCVAE.load(args.intent), MotionTracker.load(SHIPPED_STUDENT)
    dataset = VLADataset(args.dataset)
    report_path = args.out / "levers.json"
    report = json.loads(report_path.read_text()) if report_path.is_file() else {"rows": {}}
    report.update({"command": " ".join(["python", "examples/planner_levers.py", *sys.argv[1:]]),
                   "dataset": str(args.dataset), "intent": str(args.intent), "samples": len(dataset),
                   "steps": args.steps, "batch_size": args.batch_size, "episodes": args.episodes,
                   "seed": args.seed})
    for name, path in args.flows:
        evaluate_row(report, name, path, intent, tracker, args)
    if args.levers:
        prior, posterior = cached_latents(intent, dataset, args.out / "latents.safetensors")
    for latents, context, stride in args.levers:
        dropout = args.context_dropout if context else 0.0
        name = f"{latents}_ctx{context}" + (f"_drop{dropout:g}" if dropout else "") + (
            f"_stride{stride}" if stride > 1 else "")
        path = args.out / f"flow_{name}.safetensors"
        if not path.is_file():
            config = SystemTrainingConfig(flow_steps=args.steps, batch_size=args.batch_size,
                                          flow_context_frames=context, flow_latents=latents,
                                          flow_context_dropout=dropout, flow_frame_stride=stride, finetune_steps=0)
            start = time.perf_counter()
            data = flow_dataset(dataset, choose_latents(latents, prior, posterior), context_frames=context,
                                frame_stride=stride)
            flow, curve = train_flow_stage(data, config, CSVLogger(exp_name=name, log_dir=str(args.out / "logs")))
            flow.save(path)
            report["rows"][name] = {"train_seconds": round(time.perf_counter() - start, 1),
                                    "final_loss": float(sum(curve[-100:]) / len(curve[-100:]))}
        evaluate_row(report, name, path, intent, tracker, args)
    return 0


def evaluate_row(report: dict, name: str, path: Path, intent: IntentCVAE, tracker: MotionTracker,
                 args: argparse.Namespace) -> None:
    """The planner evaluation of the flow model at ``path`` as row ``name`` of ``report`` (written at once)."""
    system = PhysiFlowSystem(intent=intent, tracker=tracker, flow=MotionFlowMatcher.load(path))
    start = time.perf_counter()
    result = evaluate_planner(system, args.held_out or args.out / "held_out", episodes=args.episodes,
                              seed=args.seed)
    row = report["rows"].setdefault(name, {})
    row.update({"flow": str(path), "eval_seconds": round(time.perf_counter() - start, 1),
                **{k: result[k] for k in ROW_FIGURES}, "prior_per_task": result["ceiling_prior_per_task"],
                "posterior_per_task": result["ceiling_posterior_per_task"]})
    (args.out / "levers.json").write_text(json.dumps(report, indent=1))
    (args.out / "levers.md").write_text(markdown_table(report))
    print(name, {k: round(row[k], 3) for k in ROW_FIGURES}, flush=True)


def markdown_table(report: dict) -> str:
    """The rows of ``report`` as a markdown table (per-task prior ceilings after the summary figures)."""
    rows = report["rows"]
    tasks = list(next(iter(rows.values()))["prior_per_task"]) if rows else []
    head = ["row", *ROW_FIGURES, *(f"prior {t}" for t in tasks)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, row in rows.items():
        if "ceiling_prior" not in row:
            continue
        cells = [name, *(f"{row[k]:.3f}" for k in ROW_FIGURES), *(f"{row['prior_per_task'][t]:.2f}" for t in tasks)]
        lines.append("| " + " | ".join(cells) + " |")
    return f"Command: `{report['command']}`\n\n" + "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
