"""``python -m physiflow.bench NAME --json PATH``: run one benchmark, print its table, write its figures."""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from importlib import metadata
from pathlib import Path

from physiflow.bench import BENCHMARKS, format_table
from physiflow.bench import cvae as _cvae  # noqa: F401  (registers "cvae")
from physiflow.bench import env as _env  # noqa: F401  (registers "env")
from physiflow.bench import flow as _flow  # noqa: F401  (registers "flow")
from physiflow.bench import motion as _motion  # noqa: F401  (registers "motion")
from physiflow.bench import pipeline as _pipeline  # noqa: F401  (registers "pipeline")
from physiflow.bench import robot as _robot  # noqa: F401  (registers "robot")
from physiflow.bench import tracker as _tracker  # noqa: F401  (registers "tracker")

_PACKAGES = ("physiflow", "torch", "torchrl", "tensordict", "mujoco", "dm-control", "transformers", "peft")


def _environment() -> dict[str, object]:
    versions = {}
    for name in _PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return {"python": platform.python_version(), "machine": platform.machine(), "processor": platform.processor(),
            "packages": versions}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m physiflow.bench", description=__doc__)
    sub = parser.add_subparsers(dest="name", required=True, metavar="NAME")
    for name, (fn, add_arguments) in sorted(BENCHMARKS.items()):
        bench_parser = sub.add_parser(name, help=(fn.__doc__ or "").strip().splitlines()[0])
        bench_parser.add_argument("--json", type=Path, required=True, metavar="PATH", help="where to write figures")
        add_arguments(bench_parser)
    args = parser.parse_args(argv)
    fn, _ = BENCHMARKS[args.name]
    start = time.perf_counter()
    result = fn(args)
    print(format_table(result.rows))
    for note in result.notes:
        print(f"note: {note}")
    payload = {"benchmark": args.name, "command": " ".join(["python -m physiflow.bench", *(argv or sys.argv[1:])]),
               "figures": result.figures, "rows": result.rows, "notes": result.notes,
               "wall_s": time.perf_counter() - start, "environment": _environment()}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(payload, indent=2, default=float))
    print(f"figures written to {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
