#!/usr/bin/env bash
# README quick-start command 2 (and what .ci/run calls): set-up, then the default test suite.
# A test marked `slow` would be excluded (pyproject addopts); none is at present: the long
# experiments are CLI jobs (vias-fig2, vias-household), run outside the suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash tools/setup.sh
export MUJOCO_GL=${MUJOCO_GL:-egl}
exec .venv/bin/python -m pytest -q -n 2 "$@"
