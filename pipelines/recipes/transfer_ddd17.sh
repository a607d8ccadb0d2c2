#!/usr/bin/env bash
# The paper's transfer experiment (Table 2): the model trained on RobotCar's emulated events (the `all` model
# of robotcar.sh), tested without fine-tuning on DDD17's real events; DDD17 is test-only, φ = 60 m.
#   pipelines/recipes/transfer_ddd17.sh DATA_ROOT [OUT] | --sample [OUT] | --tiny [OUT]
# DATA_ROOT holds the DDD17 freeway recordings rec*.hdf5 (or rec*_export.hdf5); the recordings used are those of
# DDD17_RECORDINGS (default pipelines/ddd17_recordings.csv: the paper's 6, see docs/baselines.md for the paper's
# inconsistency between its Tables 2 and 5), lines `<recording>,<label>`. ROBOTCAR_RUN names the trained
# run (default: the robotcar recipe's OUT/runs/all for the same mode, trained first if missing).
# Paper: R@1 73.3–80.2 %, R@5 88.5–92.2 % over the 6 recordings.
# Outputs: OUT/shards, OUT/runs/robotcar-on-ddd17, OUT/transfer-ddd17.{csv,md}.
source "$(dirname "$0")/lib.sh"
parse_args transfer-ddd17 "$@"
case "$MODE" in
  real) default_run="$ROOT_DIR/data/recipes/robotcar/runs/all" ;;
  *) default_run="$ROOT_DIR/data/recipes/robotcar-$MODE/runs/all" ;;
esac
RUN="${ROBOTCAR_RUN:-$default_run}"
if [ ! -f "$RUN/.done" ] && [ -z "${ROBOTCAR_RUN:-}" ] && [ "$MODE" != real ]; then
  "$RECIPES/robotcar.sh" "--$MODE" "$(dirname "$(dirname "$RUN")")"
fi
[ -d "$RUN" ] || { echo "Error: $RUN: no trained RobotCar run (run robotcar.sh first or set ROBOTCAR_RUN)" >&2; exit 1; }

SHARDS="$OUT/shards"
if [ "$MODE" = tiny ]; then
  # another tiny world (seed 1) stands in for the other dataset
  if [ ! -f "$SHARDS/manifest.json" ]; then
    python -c "import sys; from pathlib import Path; from evprep.synth.tiny import make_tiny_dataset, tiny_config; \
from evprep.split.pipeline import build_split; from dataclasses import replace; \
d = make_tiny_dataset(Path(sys.argv[1]) / 'world1', seed=1); \
build_split(sorted((d.parent / 'recordings').glob('*.h5')), Path(sys.argv[1]) / 'shards', \
replace(tiny_config(seed=1), test_fraction=1.0, phi_m=60.0), overwrite=True, progress=False)" "$OUT"
  fi
else
  mkdir -p "$OUT/recordings"
  recs=()
  if [ "$MODE" = sample ]; then
    synth_sample ddd17; FLAGS=("${SAMPLE_SPLIT[@]}")
    prepare_recordings ddd17 "$OUT/raw/ddd17"  # every rec*.hdf5 → OUT/recordings/rec*.h5, in parallel
    recs=("$OUT"/recordings/*.h5)
  else
    FLAGS=()
    LIST="${DDD17_RECORDINGS:-$ROOT_DIR/pipelines/ddd17_recordings.csv}"
    [ -f "$LIST" ] || { echo "Error: $LIST: missing (lines '<recording>,<label>')" >&2; exit 1; }
    while IFS=, read -r name label; do
      case "$name" in ""|"#"*) continue ;; esac
      f="$ROOT/$name.hdf5"; [ -f "$f" ] || f="$ROOT/${name}_export.hdf5"
      [ -f "$f" ] || { echo "Error: $ROOT/$name.hdf5: missing (listed in $LIST)" >&2; exit 1; }
      rec="$OUT/recordings/$label-$name.h5"
      [ -f "$rec" ] || evprep convert ddd17 "$f" -o "$rec" -q
      recs+=("$rec")
    done < "$LIST"
  fi
  split_once "$SHARDS" "$ROOT_DIR/pipelines/ddd17.toml" "${recs[@]}" -- ${FLAGS[@]+"${FLAGS[@]}"}
fi
phi="$(python -c "import json, sys; print(json.load(open(sys.argv[1]))['thresholds']['phi_m'])" "$SHARDS/manifest.json")"
eval_on robotcar-on-ddd17 "$RUN" "$SHARDS" --phi "$phi"
compare_runs "$OUT/transfer-ddd17" "RobotCar→DDD17=$OUT/runs/robotcar-on-ddd17"
