#!/usr/bin/env bash
# Soak run (not in CI): replay -> `sapcu node` pulled at full rate for MINUTES (default 10) with the
# node's default method (sapcu) on full HDL-64E scans, sampling the node's memory every 10 s and
# every frame's latency; at the end the counts must balance exactly (published = processed +
# dropped + rejected + failed + lost), RSS stay flat; out/soak/soak.png plots both over time.
#   scripts/soak.sh                 # 10 minutes
#   scripts/soak.sh 60 --method midpoint --beams 16 --azimuth-step 1.0
set -euo pipefail
cd "$(dirname "$0")/.."
minutes="${1:-10}"
shift || true
mkdir -p out/soak
exec .venv/bin/python scripts/bench_reliability.py soak --minutes "$minutes" --method sapcu --beams 64 \
  --azimuth-step 0.1728 --plot out/soak/soak.png "$@"
