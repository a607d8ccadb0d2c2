#!/usr/bin/env bash
# The paper's MVSEC experiments (Table 1 and the left half of Table 3): Event-VPR trained on all five
# sequences together and tested on each; NetVLAD on the intensity frames (our choice: the same network, `frames`
# representation, frames at the event resolution) and SeqSLAM on the same test queries, φ = 20 m.
#   pipelines/recipes/mvsec.sh DATA_ROOT [OUT] | --sample [OUT] | --tiny [OUT]
# Paper, R@1 (%)    day1   day2   night1 night2 night3
#   Event-VPR       99.51  91.52  98.67  95.11  97.37
#   NetVLAD         98.57  96.74  96.00  92.44  82.89
#   SeqSLAM         72.61  68.42  55.37  58.68  57.72
# Outputs: OUT/shards, OUT/runs/{event-vpr,netvlad-frames,seqslam}, OUT/table3-mvsec.{csv,md} (+ -long.csv).
source "$(dirname "$0")/lib.sh"
parse_args mvsec "$@"
prepare_mvsec
train_eval event-vpr "$SHARDS"
train_eval netvlad-frames "$SHARDS" --set model.representation=frames
seqslam seqslam "$SHARDS"
compare_runs "$OUT/table3-mvsec" Event-VPR="$OUT/runs/event-vpr" NetVLAD="$OUT/runs/netvlad-frames" \
  --seqslam "$OUT/runs/seqslam"
