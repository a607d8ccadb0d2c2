#!/usr/bin/env bash
# The test command of the README: sets up .venv (first run only) and runs ruff and the whole test suite, in
# one pytest-xdist worker per core (TEST_WORKERS=N to choose, 0 for one process). Work stealing: a worker
# that runs out takes the tests still queued behind the other one's quickstart. Arguments go to pytest:
#   bash pipelines/test.sh -m "not slow"      the inner loop: every module, minus the tests marked slow
set -euo pipefail
EXTRAS=dev,train,fast source "$(dirname "$0")/env.sh"
cd "$ROOT"
ruff check .
python -m pytest -n "${TEST_WORKERS:-auto}" --dist worksteal "$@"
