#!/usr/bin/env bash
# Chooses among the catalog run's checkpoints on validation references, never on
# the test set: seed 13 (neither training's 0 nor the test's 7), 3 episodes a kind
# (haul eval takes the last two), every kind at 5 kg, 8 trials. Prints, per
# checkpoint and kind, success and on-path rates and the trials' mean worst torso
# distance from the reference's path (on path means it stays under 1 m).
#   bash scripts/validate_catalog.sh CHECKPOINT [CHECKPOINT ...]
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/catalog_refs.sh
catalog_refs val 13 3
for cp in "$@"; do
  out="runs/eval/val_$(basename "$cp" .pt)"
  [ -f "$out/results.json" ] || uv run haul eval "$cp" "${CATALOG_DATA[@]}" --masses 5 \
    --episodes 8 --out "$out"
  uv run python - "$out/results.json" <<'PY'
import json
import sys

doc = json.load(open(sys.argv[1]))
for kind, res in doc["objects"].items():
    r = res["masses"]["5.0"]
    worst = [t["max_anchor_pos_error_m"] for t in r["trial_results"]]
    print(f"{res['iterations']:>6} {kind:<18} success {r['success_rate']:4.0%}  on path "
          f"{r['on_path_rate']:4.0%}  worst torso error {sum(worst) / len(worst):.2f} m")
PY
done
