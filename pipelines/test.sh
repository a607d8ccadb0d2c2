#!/usr/bin/env bash
# The test command of the README: sets up .venv (first run only) and runs ruff and the whole test suite.
set -euo pipefail
EXTRAS=dev,train,fast source "$(dirname "$0")/env.sh"
cd "$ROOT"
ruff check .
python -m pytest "$@"
