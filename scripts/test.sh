#!/usr/bin/env bash
# Fresh machine -> set up (Debian libs, .venv, the package) -> run the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/python -m pytest "$@"
