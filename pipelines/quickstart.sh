#!/usr/bin/env bash
# The quickstart of the README: generate the synthetic MVSEC-style sample, convert it, summarise it.
# Re-running reuses what is already done. Usage: pipelines/quickstart.sh [OUT_DIR] (default data/quickstart)
set -euo pipefail
source "$(dirname "$0")/env.sh"
cd "$ROOT"
OUT="${1:-data/quickstart}"
RAW="$OUT/raw"
if [ ! -f "$RAW/.complete" ]; then
  evprep synth -o "$RAW" --preset quickstart
  touch "$RAW/.complete"
fi
for data in "$RAW"/*_data.bag; do
  name="$(basename "$data" _data.bag)"
  rec="$OUT/recordings/$name.h5"
  mkdir -p "$OUT/recordings"
  if [ ! -f "$rec" ]; then
    evprep convert mvsec "$data" --gt "$RAW/${name}_gt.bag" -o "$rec"
  fi
  evprep info "$rec"
done
