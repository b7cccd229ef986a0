#!/usr/bin/env bash
# Idempotent setup for a fresh machine: Debian libraries open3d needs, a venv, the package.
set -euo pipefail
cd "$(dirname "$0")/.."
need=()
for p in libusb-1.0-0 libgl1 libgomp1; do
  dpkg -s "$p" >/dev/null 2>&1 || need+=("$p")
done
if [ ${#need[@]} -gt 0 ]; then
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq && $SUDO apt-get install -y -qq "${need[@]}"
fi
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
# ray: the optional [ray] extra (--engine ray, issue 12), installed here so its tests run
if ! { .venv/bin/python -c "import pipeline.app.cli, msgs, threadpoolctl, torch, open3d, zmq, pykitti, fpsample, rosbags, numba, pytest, ray, foxglove, websockets, pypcd4" && [ -x .venv/bin/ruff ]; } 2>/dev/null; then
  .venv/bin/python -m pip install -q --upgrade pip
  # torch first and pinned, so nothing later pulls a CUDA build
  .venv/bin/python -m pip install -q "torch==2.13.0"
  .venv/bin/python -m pip install -q -e ".[test,ray]"
fi
# Compile the numba kernels now (pipeline/method/scan/__pycache__, objects/__pycache__, kept while
# their sources are unchanged), so that no node, worker or scan pays the compile (~50 s here) when it
# starts (issue 25); where those folders are read-only later, pipeline.method.common.kernel_cache
# copies them on. Skipped (it costs ~6 s even with the cache filled) while the method's sources (every
# sub-package) and the pinned versions are those of the last warm-up: the stamp lives in the scan
# kernels' cache folder (the ones the warm-up compiles), gone with it.
stamp=pipeline/method/scan/__pycache__/sapcu-warm-up.sha256
sum=$(cat pipeline/method/*.py pipeline/method/*/*.py node/startup.py pyproject.toml | sha256sum | cut -d' ' -f1)
if [ "$(cat "$stamp" 2>/dev/null)" != "$sum" ]; then
  # a failure (e.g. no shipped model yet) is one line; set-up goes on and nodes warm at their start
  if .venv/bin/python -m node.startup; then echo "$sum" > "$stamp" 2>/dev/null || true; fi
fi
