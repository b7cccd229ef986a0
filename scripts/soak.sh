#!/usr/bin/env bash
# Soak run (not in CI): replay -> `sapcu node` at full rate for MINUTES (default 10), reporting the
# node's memory each minute; at the end the counts must balance (published = processed + dropped
# + rejected + failed + lost) and RSS stay flat.
#   scripts/soak.sh                 # 10 minutes, midpoint method (no model needed)
#   scripts/soak.sh 60 --method sapcu --beams 64 --azimuth-step 0.1728
set -euo pipefail
cd "$(dirname "$0")/.."
minutes="${1:-10}"
shift || true
exec .venv/bin/python scripts/bench_reliability.py soak --minutes "$minutes" "$@"
