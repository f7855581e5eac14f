#!/usr/bin/env bash
# Fresh-machine setup: Debian packages for headless EGL rendering (when missing),
# a .venv at the repository root, torch's CPU wheel first, then talker_rl with
# its test and transformers extras. Idempotent: a second run installs nothing new.
set -euo pipefail
cd "$(dirname "$0")/.."

need_apt=()
ldconfig -p | grep -q 'libEGL.so.1' || need_apt+=(libegl1)
ldconfig -p | grep -q 'libEGL_mesa.so.0' || need_apt+=(libegl-mesa0)
ldconfig -p | grep -q 'libgbm.so.1' || need_apt+=(libgbm1)
ls /usr/lib/*/dri/swrast_dri.so >/dev/null 2>&1 || ls /usr/lib/*/dri/*swrast* >/dev/null 2>&1 || need_apt+=(libgl1-mesa-dri)
if [ ${#need_apt[@]} -gt 0 ]; then
  echo "setup: installing Debian packages for EGL rendering: ${need_apt[*]}"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need_apt[@]}"
fi

PYTHON=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
# The CPU build of torch 2.13.0 first: any other spec pulls a multi-GB CUDA build.
# --no-compile: Python compiles the modules it imports on first use, instead of every module of torch,
# transformers and ray (most of which the tests never import) at install time
.venv/bin/python -m pip install -q --no-compile torch==2.13.0
.venv/bin/python -m pip install -q --no-compile torch==2.13.0 -e ".[dev,hf,docs,distributed]"
.venv/bin/python -m pip check
echo "setup: done (.venv ready)"
