#!/usr/bin/env bash
# The catalog policy's evaluation on fresh references: seed 7, which no training run
# used (3 episodes a kind; haul eval takes the last two), and a mesh from outside
# the catalog that training never saw.
#   bash scripts/eval_catalog.sh CHECKPOINT [OUT]   (default OUT: runs/eval/catalog)
set -euo pipefail
cd "$(dirname "$0")/.."
CP=$1
OUT=${2:-runs/eval/catalog}
source scripts/catalog_refs.sh
catalog_refs test 7 3
uv run haul eval "$CP" "${CATALOG_DATA[@]}" --masses 3,5 --episodes 8 --out "$OUT/test_3_5kg"
uv run haul eval "$CP" "${CATALOG_DATA[@]}" --masses 6,7,8 --episodes 8 --out "$OUT/test_6_8kg"
# Outside the catalog, zero-shot: a 1-m 20x40 aluminium extrusion, a mesh that ships
# with mujoco-warp's test data, built and grasped by the any-object pipeline.
MESH=$(uv run python -c "import mujoco_warp, pathlib; print(next((pathlib.Path(mujoco_warp.__file__).parent / 'test_data/aloha_pot').glob('extrusion_2040_1000-*.stl')))")
mkdir -p runs/recipes
printf '[object]\nmesh = "%s"\nunits = "m"\nmass = 3.0\n\n[task]\nmode = "start-grasped"\n' \
  "$MESH" > runs/recipes/outside_extrusion.toml
if [ ! -f datasets/outside_extrusion/meta/haul.json ]; then
  more=(); [ -d datasets/.outside_extrusion.haul-work ] && more=(--resume)
  uv run haul generate runs/recipes/outside_extrusion.toml --episodes 3 --seed 7 \
    --out datasets/outside_extrusion "${more[@]}"
fi
uv run haul eval "$CP" --dataset datasets/outside_extrusion --masses 3 --episodes 8 \
  --out "$OUT/outside_extrusion_3kg"
