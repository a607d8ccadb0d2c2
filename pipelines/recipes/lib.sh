# Shared by the experiment recipes (sourced, not run). Every recipe takes
#   RECIPE.sh DATA_ROOT [OUT]     the real dataset (the paper's settings: pipelines/<dataset>.toml + event_vpr.toml)
#   RECIPE.sh --sample [OUT]      the synthetic sample (`evprep synth --preset small`, pipelines/recipes/sample.toml)
#   RECIPE.sh --tiny [OUT]        the tiny CI size (evprep.synth.tiny.make_tiny_dataset, a few training steps)
# Environment: DEVICE (cpu|cuda, default cpu), SYNTH_PRESET (default small), JOBS (synth processes, default 2),
# PREPARED_SHARDS (the MVSEC recipes and ablations: use this shard directory instead of preparing one),
# TRAIN_OVERRIDES (space-separated section.key=value added to every training, e.g. "train.epochs=1"),
# PREPARE_ARGS (space-separated flags added to every `evprep prepare`, e.g. "--scheduler tcp://HOST:8786" to
# convert on a Dask cluster, or "--workers 8"; docs/prepare.md).
# Every step is skipped when its output exists, so an interrupted recipe continues where it stopped.
set -euo pipefail
RECIPES="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
EXTRAS="${EXTRAS:-train}" source "$RECIPES/../env.sh"
DEVICE="${DEVICE:-cpu}"
SYNTH_PRESET="${SYNTH_PRESET:-small}"
JOBS="${JOBS:-2}"

# parse_args NAME "$@" → MODE (real|sample|tiny), ROOT, OUT, TRAIN_CONFIG, TRAIN_SET (array)
parse_args() {
  local name="$1"; shift
  case "${1:-}" in
    ""|-h|--help)
      echo "usage: $(basename "$0") DATA_ROOT [OUT] | --sample [OUT] | --tiny [OUT]" >&2; exit 2 ;;
    --sample) MODE=sample; ROOT=""; OUT="$(absolute "${2:-$ROOT_DIR/data/recipes/$name-sample}")" ;;
    --tiny) MODE=tiny; ROOT=""; OUT="$(absolute "${2:-$ROOT_DIR/data/recipes/$name-tiny}")" ;;
    *) MODE=real; ROOT="$(absolute "$1")"; OUT="$(absolute "${2:-$ROOT_DIR/data/recipes/$name}")"
       [ -d "$ROOT" ] || { echo "Error: $ROOT: no such dataset folder" >&2; exit 1; } ;;
  esac
  mkdir -p "$OUT"
  case "$MODE" in
    real) TRAIN_CONFIG="$ROOT_DIR/pipelines/event_vpr.toml"; TRAIN_SET=() ;;
    sample) TRAIN_CONFIG="$RECIPES/sample.toml"; TRAIN_SET=() ;;
    tiny) TRAIN_CONFIG="$ROOT_DIR/pipelines/tiny.toml"  # a smoke size: one step, no validation
          TRAIN_SET=(--set train.max_steps=1 --set train.epochs=1 --set train.kmeans_samples=200
                     --set train.val_fraction=0 --set mining.cache_refresh=8) ;;
  esac
  local extra=()
  read -r -a extra <<< "${TRAIN_OVERRIDES:-}"
  for o in ${extra[@]+"${extra[@]}"}; do TRAIN_SET+=(--set "$o"); done
  echo "== $name ($MODE) → $OUT"
}
ROOT_DIR="$ROOT"  # env.sh's ROOT is the repository; recipes use ROOT for the dataset
CALLER_PWD="$PWD"
cd "$ROOT_DIR"
absolute() { case "$1" in /*) echo "$1" ;; *) echo "$CALLER_PWD/$1" ;; esac; }

# train_eval NAME SHARDS [--set k=v ...]: train OUT/runs/NAME (unless done) and evaluate it on the test split
train_eval() {
  local name="$1" shards="$2"; shift 2
  local run="$OUT/runs/$name"
  if [ ! -f "$run/.done" ]; then  # a run without the marker was interrupted: start it again
    rm -rf "$run"
    evvpr train "$shards" --out "$run" --config "$TRAIN_CONFIG" ${TRAIN_SET[@]+"${TRAIN_SET[@]}"} "$@" \
      --device "$DEVICE" -q
    touch "$run/.done"
  fi
  if [ ! -f "$run/eval-test/recalls.json" ]; then
    evvpr eval "$run" "$shards" --device "$DEVICE" -q
  fi
}

# train_only NAME SHARDS [--set k=v ...]: train OUT/runs/NAME (unless done), no evaluation
train_only() {
  local name="$1" shards="$2"; shift 2
  local run="$OUT/runs/$name"
  if [ ! -f "$run/.done" ]; then
    rm -rf "$run"
    evvpr train "$shards" --out "$run" --config "$TRAIN_CONFIG" ${TRAIN_SET[@]+"${TRAIN_SET[@]}"} "$@" \
      --device "$DEVICE" -q
    touch "$run/.done"
  fi
}

# eval_on NAME RUN SHARDS [options]: evaluate a trained run on other shards into OUT/runs/NAME
eval_on() {
  local name="$1" run="$2" shards="$3"; shift 3
  if [ ! -f "$OUT/runs/$name/recalls.json" ]; then
    evvpr eval "$run" "$shards" -o "$OUT/runs/$name" --device "$DEVICE" -q "$@"
  fi
}

# seqslam NAME SHARDS [options]: SeqSLAM on the test split into OUT/runs/NAME
seqslam() {
  local name="$1" shards="$2"; shift 2
  if [ ! -f "$OUT/runs/$name/recalls.json" ]; then
    evvpr baseline seqslam "$shards" -o "$OUT/runs/$name" -q "$@"
  fi
}

# synth_sample FORMATS: the synthetic sample's raw files under OUT/raw/<format>/
synth_sample() {
  if [ ! -f "$OUT/raw/.complete-$1" ]; then
    evprep synth -o "$OUT/raw" --preset "$SYNTH_PRESET" --formats "$1" -j "$JOBS"
    touch "$OUT/raw/.complete-$1"
  fi
}

# prepare_recordings DATASET ROOT [flags]: convert every recording of ROOT into OUT/recordings with
# `evprep prepare` (in parallel; the recordings already converted are skipped), without its split: the recipes
# split with their own settings (split_once)
prepare_recordings() {
  local dataset="$1" root="$2"; shift 2
  local extra=()
  read -r -a extra <<< "${PREPARE_ARGS:-}"
  evprep prepare "$dataset" "$root" -o "$OUT" --no-split -q "$@" ${extra[@]+"${extra[@]}"}
}

# tiny_shards DIR: the tiny synthetic shard directory DIR/shards (2 traversals trav0, trav1; 64×48)
tiny_shards() {
  if [ ! -f "$1/shards/manifest.json" ]; then
    python -c "import sys; from pathlib import Path; from evprep.synth.tiny import make_tiny_dataset; \
make_tiny_dataset(Path(sys.argv[1]))" "$1"
  fi
}

# split_once SHARDS CONFIG RECORDING... [-- split flags]: evprep split unless SHARDS has a manifest
split_once() {
  local shards="$1" config="$2"; shift 2
  local recs=() flags=()
  while [ $# -gt 0 ] && [ "$1" != "--" ]; do recs+=("$1"); shift; done
  [ $# -gt 0 ] && shift && flags=("$@")
  if [ ! -f "$shards/manifest.json" ]; then
    evprep split "${recs[@]}" -o "$shards" --config "$config" ${flags[@]+"${flags[@]}"} --overwrite -q
  fi
}

# SAMPLE_SPLIT: the sample is one short loop (~400 m), so its split uses 50 m cells instead of 100 m
# (bins, thresholds λ, δ, φ and the mining sizes stay the paper's)
SAMPLE_SPLIT=(--cell 50)

# prepare_mvsec: recordings and shards of the MVSEC experiment in OUT → SHARDS
#   real: DATA_ROOT holds outdoor_{day1,day2,night1,night2,night3}_{data,gt}.{bag,hdf5} (the paper's 5 sequences)
#   sample: the synthetic sample's MVSEC bags; tiny: the tiny shard directory
MVSEC_SEQUENCES=(outdoor_day1 outdoor_day2 outdoor_night1 outdoor_night2 outdoor_night3)
prepare_mvsec() {
  SHARDS="$OUT/shards"
  if [ -n "${PREPARED_SHARDS:-}" ]; then SHARDS="$PREPARED_SHARDS"; return; fi  # shared by several recipes
  if [ "$MODE" = tiny ]; then tiny_shards "$OUT/tiny"; SHARDS="$OUT/tiny/shards"; return; fi
  local root only=() name
  if [ "$MODE" = sample ]; then
    synth_sample mvsec
    root="$OUT/raw/mvsec"
  else
    root="$ROOT"
    for name in "${MVSEC_SEQUENCES[@]}"; do only+=(--only "$name"); done
  fi
  prepare_recordings mvsec "$root" "${only[@]+"${only[@]}"}"
  local recs=()
  for name in "$OUT"/recordings/*.h5; do
    if [ "$MODE" = sample ] || [[ " ${MVSEC_SEQUENCES[*]} " == *" $(basename "$name" .h5) "* ]]; then recs+=("$name"); fi
  done
  if [ "$MODE" = sample ]; then
    split_once "$SHARDS" "$ROOT_DIR/pipelines/mvsec.toml" "${recs[@]}" -- "${SAMPLE_SPLIT[@]}"
  else
    split_once "$SHARDS" "$ROOT_DIR/pipelines/mvsec.toml" "${recs[@]}"
  fi
}

# compare_runs PREFIX [compare options] RUN...: the comparison tables (and chart) of some runs
compare_runs() {
  local prefix="$1"; shift
  evvpr compare "$@" -o "$prefix"
}
