#!/usr/bin/env bash
# The main job: set up .venv (or reuse it) and run the end-to-end demo on built-in defaults.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup_env.sh
export MUJOCO_GL=${MUJOCO_GL:-egl}
exec .venv/bin/python examples/quickstart.py "$@"
