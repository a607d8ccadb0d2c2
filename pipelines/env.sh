# Sourced by the pipeline scripts: make sure .venv exists and has the project installed with EXTRAS.
# Re-installs only when pyproject.toml changed since the last install (a stamp file records it).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
EXTRAS="${EXTRAS:-}"
VENV="$ROOT/.venv"
STAMP="$VENV/.evprep-installed${EXTRAS:+-$EXTRAS}"
if [ ! -x "$VENV/bin/python" ]; then
  python3 -m venv "$VENV"
fi
if [ ! -f "$STAMP" ] || [ "$ROOT/pyproject.toml" -nt "$STAMP" ]; then
  echo "Installing the toolkit into $VENV${EXTRAS:+ (extras: $EXTRAS)} ..."
  "$VENV/bin/python" -m pip install --quiet --upgrade pip 2>&1 | grep -v "^WARNING: Location" || true
  "$VENV/bin/python" -m pip install --quiet -e "$ROOT${EXTRAS:+[$EXTRAS]}" 2>&1 | grep -v "^WARNING: Location" || true
  "$VENV/bin/python" -c "import evprep" # fail here, clearly, if the install did not work
  touch "$STAMP"
fi
export PATH="$VENV/bin:$PATH"
