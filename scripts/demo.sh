#!/usr/bin/env bash
# Fresh machine -> set up -> the main job on the bundled defaults:
#   1. the bundled sample shape upsampled 4x (out/demo: .xyz + PNG), and
#   2. the default launch: simulated HDL-64E drive -> upsampler node (8x) -> viewer
#      (out/launch: PNG frames and a stats summary).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/sapcu demo --out out/demo
exec .venv/bin/sapcu launch launch/default.toml
