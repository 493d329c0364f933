#!/usr/bin/env bash
# The catalog policy's evaluation on fresh references: seed 7, which no training run
# used (3 episodes a kind; haul eval takes the last two), and a mesh from outside
# the catalog that training never saw.
#   bash scripts/eval_catalog.sh CHECKPOINT [OUT]   (default OUT: runs/eval/catalog)
set -euo pipefail
cd "$(dirname "$0")/.."
CP=$1
OUT=${2:-runs/eval/catalog}
KINDS=(scaffold_frame cross_brace walk_board scaffold_tube ladder pipe_with_fitting plywood_sheet)
data=()
for k in "${KINDS[@]}"; do
  ds="datasets/test_$k"
  if [ ! -f "$ds/meta/haul.json" ]; then
    more=(); [ -d "datasets/.test_$k.haul-work" ] && more=(--resume)
    uv run haul generate "datasets/${k}_carry.toml" --episodes 3 --seed 7 --out "$ds" "${more[@]}"
  fi
  data+=(--dataset "$ds")
done
uv run haul eval "$CP" "${data[@]}" --masses 3,5 --episodes 8 --out "$OUT/test_3_5kg"
uv run haul eval "$CP" "${data[@]}" --masses 6,7,8 --episodes 8 --out "$OUT/test_6_8kg"
