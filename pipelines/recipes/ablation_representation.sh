#!/usr/bin/env bash
# The paper's representation ablation (Fig. 7): EF, EVG, 4CH and EST, each with the same backbone
# (ResNet34 in the paper's setting) on the MVSEC experiment's shards. The paper: EST best.
#   pipelines/recipes/ablation_representation.sh DATA_ROOT [OUT] | --sample [OUT] | --tiny [OUT]
# Outputs: OUT/runs/repr-{ef,evg,4ch,est}, OUT/ablation-representation.{csv,md,png}.
source "$(dirname "$0")/lib.sh"
parse_args ablation-representation "$@"
prepare_mvsec
variants=() args=()
for rep in ef evg 4ch est; do
  variants+=(--variant "repr-$rep=model.representation=$rep")
  args+=("$(echo "$rep" | tr a-z A-Z)=$OUT/runs/repr-$rep")
done
python "$RECIPES/train_many.py" "$SHARDS" "$OUT/runs" --config "$TRAIN_CONFIG" ${TRAIN_SET[@]+"${TRAIN_SET[@]}"} \
  --device "$DEVICE" "${variants[@]}"
compare_runs "$OUT/ablation-representation" "${args[@]}" --chart "$OUT/ablation-representation.png" \
  --title "Representation ablation ($MODE): overall Recall@N"
