#!/usr/bin/env bash
# Set up .venv (or reuse it), lint, and run the test suite (slow tests deselected; pass -m slow for them).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup_env.sh
export MUJOCO_GL=${MUJOCO_GL:-egl}
.venv/bin/ruff check .
exec .venv/bin/python -m pytest -q -m "not slow" "$@"
