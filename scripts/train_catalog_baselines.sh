#!/usr/bin/env bash
# The reference paper's comparison on the catalog's object mix, at one env-step
# budget: the object-conditioned residual (the catalog run's settings), scratch (the
# residual's full observation, the action the whole joint target) and the blind
# fine-tuning baseline (a residual on the locomotion prior that sees neither the
# object nor its descriptor), each a new run on the catalog references, 42 envs x 48
# steps an iteration, on 30-s episodes (as the catalog run's first 10,690
# iterations). Each run resumes where it stopped: run this again to continue.
#   bash scripts/train_catalog_baselines.sh [ITERATIONS]   (default 500: 1.0 M env-steps)
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/catalog_refs.sh
catalog_refs refs 0 6
for kind in residual scratch finetune; do
  case $kind in
    residual) flags=(--object-obs --command-residual) ;;
    scratch) flags=(--object-obs) ;;  # no base to correct the command of
    finetune) flags=(--command-residual) ;;
  esac
  run=runs/catalog_baseline_$kind
  resume=(); [ -f "$run/haul_run.json" ] && resume=(--resume)
  done_its=$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['iterations'])" \
    "$run/haul_run.json" 2>/dev/null || echo 0)
  left=$(( ${1:-500} - done_its ))
  [ "$left" -gt 0 ] || continue
  uv run haul train "$kind" "${CATALOG_DATA[@]}" "${CATALOG_TRAIN[@]}" --episode-s 30 \
    "${flags[@]}" --iterations "$left" --out "$run" "${resume[@]}"
done
