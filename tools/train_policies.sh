#!/usr/bin/env bash
# Reproduce the shipped Ned policies in models/policies/ (same seeds and budgets as the shipped
# files; each file's metadata records the command that produced it). Training is deterministic
# per seed on one machine; the output path does not affect the weights.
set -euo pipefail
cd "$(dirname "$0")/.."
bash tools/setup.sh
export MUJOCO_GL=${MUJOCO_GL:-egl}
.venv/bin/vias-train-ppo --task grab --total-timesteps 400000 --seed 0 &
.venv/bin/vias-train-ppo --task put --total-timesteps 300000 --seed 0 &
wait
