#!/usr/bin/env bash
# One-step set-up for a fresh machine: system libraries for offscreen rendering (Debian, if root and
# missing), a virtual environment in .venv, and pbvic installed into it with the dev extra.
set -euo pipefail
cd "$(dirname "$0")/.."

need_apt=()
for pkg in libegl1 libegl-mesa0 libgl1 libgles2 libosmesa6; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need_apt+=("$pkg")
done
if [ ${#need_apt[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "setup: installing ${need_apt[*]} (offscreen rendering for MuJoCo)"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need_apt[@]}" >/dev/null
  else
    echo "setup: please install ${need_apt[*]} (Debian/Ubuntu) for MuJoCo's offscreen rendering" >&2
  fi
fi

PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e '.[dev]'
# compile the kernels of the tick and of the estimator once (numba caches them beside their source): no process
# compiles them later, least of all the control process before the arm's handshake
.venv/bin/python -m pbvic.control.compiled
.venv/bin/python -m pbvic.control.compiled_tick
.venv/bin/python -m pbvic.control.compiled_safety
.venv/bin/python -m pbvic.estimation.compiled
