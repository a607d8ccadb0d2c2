#!/usr/bin/env bash
# Rewrite pipelines/constraints.txt: the exact versions that the README's two commands install.
# Run it on purpose (a new dependency, a wanted upgrade), then run `bash pipelines/test.sh` and commit both.
# It installs the toolkit with every extra into a new, unconstrained virtual environment (what the package
# registry serves today, torch capped by the local wheels) and freezes that environment.
# Usage: bash pipelines/refresh-constraints.sh [PYTHON] (default python3)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PYTHON="${1:-python3}"
TMP="$(mktemp -d)"
trap 'rm -rf "$TMP"' EXIT
"$PYTHON" -m venv "$TMP/venv"
"$TMP/venv/bin/python" -m pip install --quiet --upgrade pip setuptools 2>&1 | grep -v "^WARNING: Location" || true
"$TMP/venv/bin/python" -m pip install --quiet "$ROOT[dev,train,fast]" 2>&1 | grep -v "^WARNING: Location" || true
{
  echo "# The versions the README's commands install (pipelines/env.sh passes this file to pip as constraints)."
  echo "# Written by pipelines/refresh-constraints.sh on $(date -u +%Y-%m-%d) with $("$TMP/venv/bin/python" -V);"
  echo "# refresh it on purpose, never by hand. \`pip install .\` for library users stays unpinned (pyproject.toml)."
  "$TMP/venv/bin/python" -m pip freeze --all | grep -v -i "^event-vpr-toolkit\b" | LC_ALL=C sort -f
} > "$ROOT/pipelines/constraints.txt.partial"
mv "$ROOT/pipelines/constraints.txt.partial" "$ROOT/pipelines/constraints.txt"
echo "wrote $ROOT/pipelines/constraints.txt ($(grep -vc '^#' "$ROOT/pipelines/constraints.txt") packages)"
