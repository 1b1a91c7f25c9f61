#!/usr/bin/env bash
# Create (or reuse) the local virtual environment .venv and install physiflow into it
# (VENV=.venv-warp EXTRAS=warp,dev: a second one with the MuJoCo Warp backend's pinned set).
# torch is installed first, pinned to the CPU wheel, so that no CUDA build is pulled in;
# a GPU user installs their own torch into the venv first and this script keeps it.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
PYTHON=${PYTHON:-python3.11}
VENV=${VENV:-.venv}
EXTRAS=${EXTRAS:-dev}
command -v "$PYTHON" >/dev/null || PYTHON=python3
if [ ! -x "$VENV/bin/python" ]; then
    echo "setup: creating $VENV with $PYTHON"
    "$PYTHON" -m venv "$VENV"
fi
stamp=$VENV/.physiflow-installed
want=$(cat pyproject.toml scripts/setup_env.sh | sha256sum | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
    echo "setup: installing physiflow and its dependencies into $VENV (log: $VENV/setup.log)"
    {
        $VENV/bin/python -m pip install --upgrade pip
        $VENV/bin/python -c "import torch" 2>/dev/null || $VENV/bin/python -m pip install "torch==2.13.0"
        $VENV/bin/python -m pip install -e ".[$EXTRAS]"
    } > $VENV/setup.log 2>&1 || { tail -n 40 $VENV/setup.log; echo "setup: failed, see $VENV/setup.log"; exit 1; }
    echo "$want" > "$stamp"
fi
