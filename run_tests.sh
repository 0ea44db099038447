#!/usr/bin/env bash
# Runs the whole test suite (set-up first, so it works in a fresh clone).
set -euo pipefail
cd "$(dirname "$0")"
./setup.sh --no-data
exec .venv/bin/python -m pytest "$@"
