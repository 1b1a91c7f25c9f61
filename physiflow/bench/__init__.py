"""Benchmarks: ``python -m physiflow.bench NAME --json PATH``.

Each benchmark is a function ``run(args) -> BenchResult`` registered under a name with
:func:`register`; the entry point prints its table and writes its figures (plus the machine and
package versions) to the JSON file.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from dataclasses import dataclass, field


def positive_int(text: str) -> int:
    """argparse type: an integer > 0 (a usage error, exit 2, otherwise)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {value}")
    return value


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0 (a usage error, exit 2, otherwise)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {value}")
    return value


def latency_ms(fn: Callable[[], object], repeats: int, *, warmup: int = 3) -> dict[str, float]:
    """Wall-clock milliseconds of ``fn()`` without gradients, after ``warmup`` untimed calls: ``mean``, ``p50``
    (the median) and ``p99`` over ``repeats`` calls (the one timer of the benchmarks)."""
    import numpy as np
    import torch  # here, not at the top: ``python -m physiflow.bench --help`` imports no heavy library

    with torch.no_grad():
        for _ in range(warmup):
            fn()
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            fn()
            times.append(1e3 * (time.perf_counter() - start))
    return {"mean": float(np.mean(times)), "p50": float(np.median(times)), "p99": float(np.percentile(times, 99))}


def zero_actions(td):
    """A policy writing zero actions ``[*batch, 29]`` (what the env-rate timings step with)."""
    import torch

    return td.set("action", torch.zeros(td.batch_size + (29,), device=td.device))


def env_steps_per_s(env, steps: int, *, warmup: int = 10) -> float:
    """Env steps per second of ``env.rollout(steps)`` with :func:`zero_actions` (all envs counted), after a
    ``warmup``-step rollout."""
    env.rollout(warmup, policy=zero_actions, break_when_any_done=False)
    start = time.perf_counter()
    env.rollout(steps, policy=zero_actions, break_when_any_done=False)
    return steps * env.batch_size.numel() / (time.perf_counter() - start)


RunFn = Callable[[argparse.Namespace], "BenchResult"]
ArgsFn = Callable[[argparse.ArgumentParser], None]
BENCHMARKS: dict[str, tuple[RunFn, ArgsFn]] = {}


@dataclass
class BenchResult:
    """Named figures (what goes to the JSON) and table rows (what goes to stdout)."""

    figures: dict[str, float | int | str | None]
    rows: list[dict[str, object]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def register(name: str, add_arguments: Callable[[argparse.ArgumentParser], None] = lambda parser: None):
    """Decorator registering ``run(args) -> BenchResult`` as benchmark ``name``."""

    def wrap(fn: Callable[[argparse.Namespace], BenchResult]):
        BENCHMARKS[name] = (fn, add_arguments)
        return fn

    return wrap


def format_table(rows: list[dict[str, object]]) -> str:
    """Plain-text table of dict rows (columns in first-seen order, floats to 4 significant digits)."""
    if not rows:
        return ""
    columns = list(dict.fromkeys(key for row in rows for key in row))

    def cell(value: object) -> str:
        return f"{value:.4g}" if isinstance(value, float) else str(value)

    cells = [[cell(row.get(c, "")) for c in columns] for row in rows]
    widths = [max(len(c), *(len(r[i]) for r in cells)) for i, c in enumerate(columns)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(columns, widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)) for r in cells]
    return "\n".join(lines)
