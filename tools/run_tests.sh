#!/usr/bin/env bash
# README quick-start command 2 (and what .ci/run calls): set-up, then the default test suite.
# Long experiments are marked `slow` and excluded; run them with: .venv/bin/pytest -m slow
set -euo pipefail
cd "$(dirname "$0")/.."
bash tools/setup.sh
export MUJOCO_GL=${MUJOCO_GL:-egl}
exec .venv/bin/python -m pytest -q -n 2 "$@"
