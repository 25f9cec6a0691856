#!/usr/bin/env bash
# One-time, idempotent set-up for a fresh machine: system GL libraries for headless MuJoCo
# rendering, a virtual environment in .venv, the pinned CPU torch wheel first (an open torch
# requirement would pull a multi-GB CUDA build), then this project with its dev extras.
set -euo pipefail
cd "$(dirname "$0")/.."

stamp=.venv/.vias-setup-stamp
want=$(cat pyproject.toml setup.py | sha256sum | cut -d' ' -f1)
# a finished .venv: Python 3.11, pip, and this pyproject's stamp
is_py311() { "$1" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))' 2>/dev/null; }
venv_usable() { [ -x .venv/bin/python ] && is_py311 .venv/bin/python && .venv/bin/python -m pip --version >/dev/null 2>&1; }
venv_done() { venv_usable && [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; }

PY=${PYTHON:-python3}
py_refused() {
  echo "[setup] error: VIAS needs Python 3.11 (pyproject requires-python); $PY is $("$PY" --version 2>&1 | head -n1). Set PYTHON=/path/to/python3.11" >&2
  exit 2
}
# a .venv still to make needs Python 3.11: refused before any package is installed for it (a usable
# 3.11 .venv whose stamp is out of date only needs the pip step, whatever python3 is now)
venv_usable || is_py311 "$PY" || py_refused

APT_PKGS=(libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6)  # headless MuJoCo rendering: always needed
venv_done || APT_PKGS+=(python3-venv)  # only to make the .venv
installed() { dpkg-query -W -f='${Status}' "$1" 2>/dev/null | grep -q 'ok installed'; }  # not "deinstall ... config-files"
missing=()
if ! command -v dpkg-query >/dev/null; then
  # not Debian or Ubuntu: nothing to ask apt for; say what the packages are for and go on
  echo "[setup] no dpkg here (not Debian or Ubuntu): install the EGL or OSMesa GL libraries (headless MuJoCo rendering) and Python 3.11's venv module yourself; going on"
else
  for p in "${APT_PKGS[@]}"; do installed "$p" || missing+=("$p"); done
fi
if [ ${#missing[@]} -gt 0 ]; then
  echo "[setup] installing system packages: ${missing[*]}"
  if [ "$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi
  if [ -n "$SUDO" ] && ! command -v sudo >/dev/null; then
    echo "[setup] error: missing system packages ${missing[*]}, and no sudo to install them; as root run: apt-get install -y ${missing[*]}" >&2
    exit 2
  fi
  # two commands, not `update && install`: under set -e a failed update inside && would skip the
  # install silently and the set-up would go on without the packages
  $SUDO apt-get update -qq
  $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
fi

# a finished .venv is used as it is, whatever python3 is on the PATH now (a machine whose python3
# is 3.12 beside a 3.11 would refuse it otherwise)
if venv_done; then
  exit 0
fi

if ! venv_usable; then
  # also when an earlier attempt left a .venv without pip (python3-venv was missing then), or one
  # of another Python (it was kept before when its stamp matched)
  echo "[setup] creating .venv"
  "$PY" -m venv --clear .venv
  rm -f .venv/.vias-setup-stamp
fi
echo "[setup] installing torch==2.13.0 (CPU wheel) and the project"
log=.venv/setup.log
pipi() { .venv/bin/python -m pip install "$@" >>"$log" 2>&1 || { tail -n 40 "$log"; echo "[setup] pip install $* failed; full log: $log" >&2; exit 1; }; }
: >"$log"
pipi --upgrade pip
# these machines' pip set-up serves torch 2.13.0 as the CPU wheel from local disk; elsewhere set
# VIAS_TORCH_INDEX=https://download.pytorch.org/whl/cpu, or plain PyPI picks the multi-GB CUDA build
pipi torch==2.13.0 ${VIAS_TORCH_INDEX:+--index-url "$VIAS_TORCH_INDEX"}
pipi -e ".[dev]"
.venv/bin/python -c "import torch, mujoco, pinocchio, ruckig, onnxruntime, rerun; assert torch.__version__.startswith('2.13.0')" 
echo "$want" > "$stamp"
echo "[setup] done"
