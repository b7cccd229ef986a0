#!/usr/bin/env bash
# Fresh machine -> set up -> the main job on the bundled defaults:
#   1. the bundled sample shape upsampled 4x (out/demo: .xyz + PNG), and
#   2. the default launch: simulated HDL-64E drive at full resolution (64 beams, 0.1728 deg,
#      ~130k points a scan, 10 scans) -> upsampler node (8x) -> viewer (out/launch_default: PNG
#      frames and summary.json). It ends by itself on the replay's end of stream and prints a
#      table of frames in/out/dropped/rejected per process (52 s in all on a 2-core CPU, set-up
#      and street building included; the street is cached after the first run).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/sapcu demo --out out/demo
exec .venv/bin/sapcu launch launch/default.toml
