#!/usr/bin/env bash
# Reproduce the shipped Ned policies in models/policies/ (same seeds and budgets as the shipped
# files; each file's metadata records the command and the commit that produced it). Training is
# deterministic per seed for one code version on one machine (the output path does not affect the
# weights); another commit can give another network of about the same quality, and another machine
# possibly one of lower quality (the VIAS Put's command gave 0.50 on the 25 Dec VM, at f7b0bd9 as at 9c4a79b,
# against the shipped 0.98; there it reached >= 0.9 on 2 of seeds 0-5, and with --total-timesteps 1000000
# it gave 0.88 / 0.98 / 0.94 on seeds 0-2;
# README, "Reproducing the files"). The files
# were trained when models/policies/ was the default output; it is named with --out now.
#   VIAS-PPO (the ned_sim default; SIMULATED critic sim-noisy): grab_vias_ppo.onnx, put_vias_ppo.onnx
#   plain PPO (profile ned_sim_ppo, the comparison):            grab_ppo.onnx, put_ppo.onnx
# The VIAS Put starts its episodes where the VIAS Grab policy ends (--put-start after_policy_grab,
# reading models/policies/grab_vias_ppo.onnx), so the Grabs are trained first.
# Two jobs at a time on a 2-core machine: ~10-25 min for the Grab pair; the Put pair took 21 min (PPO)
# and 62 min (VIAS, a Grab episode per reset) on 17 Dec, beside other jobs.
set -euo pipefail
cd "$(dirname "$0")/.."
bash tools/setup.sh
export MUJOCO_GL=${MUJOCO_GL:-egl}
# `wait PID` returns that job's status, so set -e stops the script when a training fails (a bare
# `wait` returns 0 whatever the jobs did: the VIAS Put would train from a Grab file that failed);
# the trap stops the other job of the pair then, so no training is left writing behind a rerun
trap 'kill $(jobs -p) 2>/dev/null || true' EXIT
.venv/bin/vias-train-vias-ppo --task grab --total-timesteps 400000 --seed 0 --out models/policies/grab_vias_ppo.onnx & a=$!
.venv/bin/vias-train-ppo --task grab --total-timesteps 400000 --seed 0 --out models/policies/grab_ppo.onnx & b=$!
wait "$a"; wait "$b"
.venv/bin/vias-train-vias-ppo --task put --total-timesteps 500000 --seed 0 --put-start after_policy_grab --out models/policies/put_vias_ppo.onnx & a=$!
.venv/bin/vias-train-ppo --task put --total-timesteps 300000 --seed 0 --out models/policies/put_ppo.onnx & b=$!
wait "$a"; wait "$b"
