#!/usr/bin/env bash
# The paper's backbone ablation (Fig. 8): VGG16, AlexNet, ResNet34 and "two other ResNet with different network
# capacities" (not named: ResNet18 and ResNet50 are our choice) with the EST representation on the MVSEC
# experiment's shards. The paper: no significant difference (ResNet34 chosen).
#   pipelines/recipes/ablation_backbone.sh DATA_ROOT [OUT] | --sample [OUT] | --tiny [OUT]
# Outputs: OUT/runs/backbone-*, OUT/ablation-backbone.{csv,md,png}.
source "$(dirname "$0")/lib.sh"
parse_args ablation-backbone "$@"
prepare_mvsec
variants=() args=()
for backbone in vgg16 alexnet resnet18 resnet34 resnet50; do
  variants+=(--variant "backbone-$backbone=model.backbone=$backbone")
  args+=("$backbone=$OUT/runs/backbone-$backbone")
done
python "$RECIPES/train_many.py" "$SHARDS" "$OUT/runs" --config "$TRAIN_CONFIG" ${TRAIN_SET[@]+"${TRAIN_SET[@]}"} \
  --device "$DEVICE" "${variants[@]}"
compare_runs "$OUT/ablation-backbone" "${args[@]}" --chart "$OUT/ablation-backbone.png" \
  --title "Backbone ablation ($MODE): overall Recall@N"
