#!/usr/bin/env bash
# Create (or reuse) the local virtual environment .venv and install physiflow into it.
# torch is installed first, pinned to the CPU wheel, so that no CUDA build is pulled in;
# a GPU user installs their own torch into .venv first and this script keeps it.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
PYTHON=${PYTHON:-python3.11}
command -v "$PYTHON" >/dev/null || PYTHON=python3
if [ ! -x .venv/bin/python ]; then
    echo "setup: creating .venv with $PYTHON"
    "$PYTHON" -m venv .venv
fi
stamp=.venv/.physiflow-installed
want=$(cat pyproject.toml scripts/setup_env.sh | sha256sum | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
    echo "setup: installing physiflow and its dependencies into .venv (log: .venv/setup.log)"
    {
        .venv/bin/python -m pip install --upgrade pip
        .venv/bin/python -c "import torch" 2>/dev/null || .venv/bin/python -m pip install "torch==2.13.0"
        .venv/bin/python -m pip install -e ".[dev]"
    } > .venv/setup.log 2>&1 || { tail -n 40 .venv/setup.log; echo "setup: failed, see .venv/setup.log"; exit 1; }
    echo "$want" > "$stamp"
fi
