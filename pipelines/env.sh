# Sourced by the pipeline scripts: make sure .venv exists and has the project installed with EXTRAS, at the
# versions pinned in pipelines/constraints.txt (pipelines/refresh-constraints.sh rewrites that file on purpose).
# Re-installs only when pyproject.toml or the constraints changed since the last install, or when no earlier
# install covered EXTRAS (a stamp file per install records its extras: dev,train,fast covers train,fast).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
EXTRAS="${EXTRAS:-}"
VENV="$ROOT/.venv"
CONSTRAINTS="$ROOT/pipelines/constraints.txt"
STAMP="$VENV/.evprep-installed${EXTRAS:+-$EXTRAS}"
if [ ! -x "$VENV/bin/python" ]; then
  python3 -m venv "$VENV"
fi
# an up-to-date stamp whose extras include every extra asked for
covered=""
for stamp in "$VENV"/.evprep-installed*; do
  [ -f "$stamp" ] && [ "$stamp" -nt "$ROOT/pyproject.toml" ] && [ "$stamp" -nt "$CONSTRAINTS" ] || continue
  have=",${stamp##*/.evprep-installed-},"
  missing=""
  for extra in ${EXTRAS//,/ }; do
    [[ "$have" == *",$extra,"* ]] || missing=1
  done
  [ -z "$missing" ] && covered=1 && break
done
if [ -z "$covered" ]; then
  echo "Installing the toolkit into $VENV${EXTRAS:+ (extras: $EXTRAS)} ..."
  # pip and setuptools pinned too; the build runs in this environment, with the pinned setuptools
  "$VENV/bin/python" -m pip install --quiet -c "$CONSTRAINTS" --upgrade pip setuptools 2>&1 \
    | grep -v "^WARNING: Location" || true
  "$VENV/bin/python" -m pip install --quiet -c "$CONSTRAINTS" --no-build-isolation -e "$ROOT${EXTRAS:+[$EXTRAS]}" 2>&1 \
    | grep -v "^WARNING: Location" || true
  "$VENV/bin/python" -c "import evprep" # fail here, clearly, if the install did not work
  touch "$STAMP"
fi
export PATH="$VENV/bin:$PATH"
