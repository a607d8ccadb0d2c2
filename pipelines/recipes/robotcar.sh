#!/usr/bin/env bash
# The paper's Oxford RobotCar experiments: models trained on all traversals, on the day (sun/cloud)
# traversals only and on the night traversals only, each tested per condition on the test split of all
# traversals (φ = 20 m) — so the day model meets unseen weather (overcast, rain, snow) and night, as in the
# paper's Fig. 6 text; NetVLAD on frames and SeqSLAM on the same queries (right half of Table 3). Events are
# emulated from the Bayer images by `evprep convert robotcar`.
#   pipelines/recipes/robotcar.sh DATA_ROOT [OUT] | --sample [OUT] | --tiny [OUT]
# DATA_ROOT holds one folder per traversal (<date>/stereo/centre/*.png, <date>/gps/ins.csv). The traversals
# and their conditions come from CONDITIONS (default pipelines/robotcar_conditions.csv: the paper's Table 7),
# lines `<traversal folder>,<condition>`. Recordings are named <condition>-<traversal>, so columns group by
# condition. DAY_CONDITIONS (default "sun_cloud") and NIGHT_CONDITIONS (default "night"): the conditions the
# day-only and night-only models train on (space-separated).
# Paper, R@1 (%)    cloud  rain   snow   night
#   Event-VPR       91.81  90.95  93.29  91.80
#   NetVLAD         99.34  98.57  99.84  99.67
#   SeqSLAM         73.10  63.37  69.98  57.32
# Outputs: OUT/shards-{all,day,night}, OUT/runs/*, OUT/robotcar-models.{csv,md}, OUT/table3-robotcar.{csv,md}.
source "$(dirname "$0")/lib.sh"
parse_args robotcar "$@"

mkdir -p "$OUT/recordings"
NIGHT_CONDITIONS="${NIGHT_CONDITIONS:-night}"
if [ "$MODE" = tiny ]; then
  DAY_CONDITIONS="${DAY_CONDITIONS:-sun_cloud}"
  # three traversals of the tiny loop stand in for a sun/cloud, a rain (unseen weather) and a night traversal
  if [ ! -f "$OUT/tiny/recordings/trav2.h5" ]; then
    python -c "import sys; from pathlib import Path; from evprep.synth.tiny import make_tiny_dataset; \
make_tiny_dataset(Path(sys.argv[1]), traversals=3)" "$OUT/tiny"
  fi
  ln -sf "$OUT/tiny/recordings/trav0.h5" "$OUT/recordings/sun_cloud-trav0.h5"
  ln -sf "$OUT/tiny/recordings/trav1.h5" "$OUT/recordings/rain-trav1.h5"
  ln -sf "$OUT/tiny/recordings/trav2.h5" "$OUT/recordings/night-trav2.h5"
  SPLIT_CONFIG="$ROOT_DIR/pipelines/robotcar.toml"
  SPLIT_FLAGS=(--window time:100ms --min-events 10 --cell 30 --test-fraction 0.3 --min-speed 0 --random-negatives 20 --hard-negatives 5)
else
  if [ "$MODE" = sample ]; then
    synth_sample robotcar
    CONDITIONS="$OUT/raw/robotcar/conditions.csv"  # the sample's traversals are named day<k> / night<k>
    for d in "$OUT"/raw/robotcar/*/; do n="$(basename "$d")"; echo "$n,${n%%[0-9]*}"; done > "$CONDITIONS"
    TRAVERSALS="$OUT/raw/robotcar"
    SPLIT_FLAGS=("${SAMPLE_SPLIT[@]}")
    DAY_CONDITIONS="${DAY_CONDITIONS:-day}"
  else
    CONDITIONS="${CONDITIONS:-$ROOT_DIR/pipelines/robotcar_conditions.csv}"; TRAVERSALS="$ROOT"; SPLIT_FLAGS=()
    DAY_CONDITIONS="${DAY_CONDITIONS:-sun_cloud}"
    [ -f "$CONDITIONS" ] || { echo "Error: $CONDITIONS: missing (lines '<traversal folder>,<condition>')" >&2; exit 1; }
  fi
  SPLIT_CONFIG="$ROOT_DIR/pipelines/robotcar.toml"
  if [ "$CONDITIONS" = "$TRAVERSALS/conditions.csv" ]; then
    # every traversal of conditions.csv → OUT/recordings/<condition>-<traversal>.h5, in parallel
    prepare_recordings robotcar "$TRAVERSALS"
  else  # a conditions list kept outside the dataset folder (the paper's Table 7 by default)
    while IFS=, read -r trav cond; do
      case "$trav" in ""|"#"*) continue ;; esac
      [ -d "$TRAVERSALS/$trav" ] || { echo "Error: $TRAVERSALS/$trav: no such traversal folder (listed in $CONDITIONS)" >&2; exit 1; }
      rec="$OUT/recordings/$cond-$trav.h5"
      [ -f "$rec" ] || evprep convert robotcar "$TRAVERSALS/$trav" -o "$rec" -q
    done < "$CONDITIONS"
  fi
fi

# the recordings of the given conditions (space-separated), e.g. in_conditions "sun_cloud" → day
in_conditions() {
  local r c
  for r in "$OUT"/recordings/*.h5; do
    for c in $1; do case "$(basename "$r")" in "$c"-*) echo "$r" ;; esac; done
  done
}
all=("$OUT"/recordings/*.h5)
mapfile -t day < <(in_conditions "$DAY_CONDITIONS")
mapfile -t night < <(in_conditions "$NIGHT_CONDITIONS")
[ ${#night[@]} -gt 0 ] && [ ${#day[@]} -gt 0 ] || \
  { echo "Error: need traversals of the day conditions ($DAY_CONDITIONS) and the night conditions ($NIGHT_CONDITIONS)" >&2; exit 1; }
echo "day model trains on: $(for r in "${day[@]}"; do basename "$r" .h5; done | tr '\n' ' ')"
echo "night model trains on: $(for r in "${night[@]}"; do basename "$r" .h5; done | tr '\n' ' ')"
split_once "$OUT/shards-all" "$SPLIT_CONFIG" "${all[@]}" -- ${SPLIT_FLAGS[@]+"${SPLIT_FLAGS[@]}"}
# The day-only and night-only models are tested on the test split of all traversals, so their training
# bins must keep the buffer from every test bin of shards-all, also those of the other condition: their own
# split cannot see those, so it gets a 10 m wider buffer (GPS disagreement between traversals), and the
# guarantee is checked below.
buffer="$(python -c "import json, sys; print(json.load(open(sys.argv[1]))['thresholds']['buffer_m'] + 10)" \
  "$OUT/shards-all/manifest.json")"
split_once "$OUT/shards-day" "$SPLIT_CONFIG" "${day[@]}" -- ${SPLIT_FLAGS[@]+"${SPLIT_FLAGS[@]}"} --buffer "$buffer"
split_once "$OUT/shards-night" "$SPLIT_CONFIG" "${night[@]}" -- ${SPLIT_FLAGS[@]+"${SPLIT_FLAGS[@]}"} --buffer "$buffer"
# Check: no training place of the day/night models lies within the buffer of a test place of shards-all
# (true when the traversals follow one route, so that the seeded cell assignment is the same).
python - "$OUT" <<'PY'
import sys
from scipy.spatial import cKDTree
from evprep.shards import ShardSet
out = sys.argv[1]
test = ShardSet(f"{out}/shards-all", verify=False)
tb = test.bins[test.bins["split"] == "test"][["easting", "northing"]].to_numpy()
buffer = test.manifest["thresholds"]["buffer_m"]
for part in ("day", "night"):
    s = ShardSet(f"{out}/shards-{part}", verify=False)
    train = s.bins[s.bins["split"] == "train"][["easting", "northing"]].to_numpy()
    gap = float(cKDTree(tb).query(train)[0].min()) if len(train) else float("inf")
    if gap < buffer:
        sys.exit(f"Error: shards-{part}: a training bin lies {gap:.1f} m from a test bin of shards-all "
                 f"(< buffer {buffer} m); split with a fixed seed and cell size")
    print(f"shards-{part}: nearest training bin to a shards-all test bin: {gap:.1f} m")
PY

train_eval all "$OUT/shards-all"
train_only day-only "$OUT/shards-day"  # the day and night models are tested on the all-traversal test split
train_only night-only "$OUT/shards-night"
eval_on day-only-on-all "$OUT/runs/day-only" "$OUT/shards-all"
eval_on night-only-on-all "$OUT/runs/night-only" "$OUT/shards-all"
train_eval netvlad-frames "$OUT/shards-all" --set model.representation=frames
seqslam seqslam "$OUT/shards-all"

groups=()
for c in $(for r in "${all[@]}"; do b="$(basename "$r" .h5)"; echo "${b%%-*}"; done | sort -u); do
  groups+=(--group "$c=$c-*")
done
compare_runs "$OUT/robotcar-models" All="$OUT/runs/all" Day="$OUT/runs/day-only-on-all" \
  Night="$OUT/runs/night-only-on-all" "${groups[@]}"
compare_runs "$OUT/table3-robotcar" Event-VPR="$OUT/runs/all" NetVLAD="$OUT/runs/netvlad-frames" \
  --seqslam "$OUT/runs/seqslam" "${groups[@]}"
