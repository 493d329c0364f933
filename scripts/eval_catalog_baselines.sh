#!/usr/bin/env bash
# The three runs of scripts/train_catalog_baselines.sh at one iteration, on the catalog
# policy's fresh test references (seed 7; scripts/eval_catalog.sh makes them), 4 trials
# a mass and kind.
#   bash scripts/eval_catalog_baselines.sh [ITERATION] [OUT]   (default 500, runs/eval)
set -euo pipefail
cd "$(dirname "$0")/.."
IT=${1:-500}
OUT=${2:-runs/eval}
source scripts/catalog_refs.sh
catalog_refs test 7 3
for kind in residual scratch finetune; do
  uv run haul eval "runs/catalog_baseline_$kind/model_$IT.pt" "${CATALOG_DATA[@]}" \
    --masses 1,3,5 --episodes 4 --out "$OUT/catalog_baseline_${kind}_$IT"
done
