#!/usr/bin/env bash
# README quick-start command 1: set-up, then the Ned twin demo (Grab then Put, Rerun log written).
set -euo pipefail
cd "$(dirname "$0")/.."
bash tools/setup.sh
export MUJOCO_GL=${MUJOCO_GL:-egl}
exec .venv/bin/vias-runtime --profile ned_sim "$@"
