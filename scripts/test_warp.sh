#!/usr/bin/env bash
# Set up .venv-warp (the warp extra's pinned mujoco / mujoco-warp / dm-control set) and run the MuJoCo Warp
# backend's tests and its benchmark against C MuJoCo. The first run compiles MuJoCo Warp's kernels (minutes).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
VENV=.venv-warp EXTRAS=warp,dev bash scripts/setup_env.sh
export MUJOCO_GL=${MUJOCO_GL:-egl}
.venv-warp/bin/python -m pytest -q tests/test_warp_backend.py "$@"
.venv-warp/bin/python -m physiflow.bench backends --json outputs/bench/backends.json
