#!/usr/bin/env bash
# Set up everything collect needs on a fresh Debian machine with Python 3.11: apt packages,
# a virtual environment in .venv, and the Python stack from one pinned resolve.
# Safe to run again: each step is skipped when it is already done.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3

# System libraries: ffmpeg (LeRobot video), OSMesa/EGL (pyrender offscreen), libGL for OpenCV,
# and Debian's headless Chromium, in which the tests open the viewer page.
need_apt=()
for pkg in ffmpeg libosmesa6 libegl1 libgl1 libgbm1 chromium-headless-shell; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need_apt+=("$pkg")
done
if ((${#need_apt[@]})); then
  SUDO=""; [[ $(id -u) -ne 0 ]] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need_apt[@]}" >/dev/null
fi

[[ -x .venv/bin/python ]] || "$PY" -m venv .venv
stamp=.venv/.collect-installed
want=$(cat pyproject.toml requirements/constraints.txt | sha256sum | cut -d' ' -f1)
if [[ ! -f $stamp || $(cat "$stamp") != "$want" ]]; then
  .venv/bin/python -m pip install -q --upgrade "pip>=26,<27"
  # One resolve, every version pinned by the constraints file (torch 2.10 included).
  .venv/bin/python -m pip install -q -c requirements/constraints.txt -e ".[dev]"
  # pyrender pins PyOpenGL 3.1.0, which breaks OSMesa; 3.1.10 works (pip's warning is expected).
  .venv/bin/python -m pip install -q --no-deps "PyOpenGL==3.1.10" 2>/dev/null
  echo "$want" > "$stamp"
fi
.venv/bin/python -c "import collect, pinocchio, coal, mcap, lerobot" >/dev/null
echo "collect is set up in .venv (run: .venv/bin/collect --help)"
