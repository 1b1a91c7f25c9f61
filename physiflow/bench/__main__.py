"""``python -m physiflow.bench NAME --json PATH``: run one benchmark, print its table, write its figures."""

from __future__ import annotations

import argparse
import importlib
import json
import platform
import sys
import time
from importlib import metadata
from pathlib import Path

from physiflow.bench import BENCHMARKS, format_table

NAMES = ("backends", "cvae", "ego_view", "env", "flow", "motion", "physics", "pipeline", "robot", "tracker")
"""Each benchmark lives in ``physiflow.bench.<name>``, imported only when it is asked for (its module pulls in
torch, MuJoCo or transformers), so that ``--help`` and usage errors answer at once."""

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
    words = sys.argv[1:] if argv is None else argv
    for name in NAMES:
        if name in words[:1]:
            importlib.import_module(f"physiflow.bench.{name}")  # registers it
            fn, add_arguments = BENCHMARKS[name]
            bench_parser = sub.add_parser(name, help=(fn.__doc__ or "").strip().splitlines()[0])
            add_arguments(bench_parser)
        else:
            bench_parser = sub.add_parser(name, help=f"see: python -m physiflow.bench {name} --help")
        bench_parser.add_argument("--json", type=Path, required=True, metavar="PATH", help="where to write figures")
    args = parser.parse_args(argv)
    if args.json.is_dir():
        parser.error(f"--json {args.json} is a folder; give a file path")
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
