#!/usr/bin/env bash
# The GPU checks, as one run: haul's training throughput on MuJoCo Warp (Stage 2
# tracking and Stage 3 carrying) next to mjlab's own G1 tracking task on the same
# GPU, and short Stage-2 and Stage-3 training runs on the GPU.
# Every step runs even if one before it failed; each step's output and exit
# status land in $OUT (default ./gpu_check), a summary in $OUT/summary.json.
#
#   OUT=/tmp/gpu bash scripts/gpu_check.sh          # on a machine with a CUDA GPU
#   ENVS=4096 CARRY_ENVS=1024 ITERATIONS=5          # the defaults
set -u
OUT=${OUT:-gpu_check}
ENVS=${ENVS:-4096}
CARRY_ENVS=${CARRY_ENVS:-1024}
ITERATIONS=${ITERATIONS:-5}
mkdir -p "$OUT"
if [ -x "$(pyenv root 2>/dev/null)/versions/3.12.1/bin/python3.12" ]; then
  export UV_PYTHON="$(pyenv root)/versions/3.12.1/bin/python3.12"
fi
export MUJOCO_GL=${MUJOCO_GL:-egl}
haul() { uv run --offline haul "$@"; }

step() {  # step NAME COMMAND...: run it, keep stdout/stderr and the exit status
  local name=$1; shift
  local t0=$SECONDS
  "$@" >"$OUT/$name.out" 2>"$OUT/$name.err"
  local rc=$?
  echo "{\"step\": \"$name\", \"rc\": $rc, \"wall_s\": $((SECONDS - t0))}" >>"$OUT/steps.jsonl"
  echo "$name: rc $rc in $((SECONDS - t0)) s" >&2
}

: >"$OUT/steps.jsonl"
step nvidia_smi nvidia-smi
# A small reference set (3 default-recipe episodes, 12-18 s each: Stage-3 training
# holds out the last two) and its mjlab motion.
step demo haul demo --episodes 3 --out "$OUT/ds"
step export haul dataset export "$OUT/ds" --format mjlab-npz --out "$OUT/npz"
MOTION=$(ls "$OUT"/npz/*.npz 2>/dev/null | head -1)
# mjlab's own G1 tracking task on this GPU: the yardstick.
step mjlab_tracking uv run --offline python scripts/mjlab_tracking_bench.py "$MOTION" \
  --envs "$ENVS" --device cuda:0
# haul's training benches, both stages: CPU, then the GPU (MuJoCo Warp worlds).
step bench_train_cpu haul bench train --dataset "$OUT/ds" --json
step bench_train_cuda haul bench train --device cuda --dataset "$OUT/ds" --envs "$ENVS" \
  --carry-envs "$CARRY_ENVS" --json
# Stage 2 and Stage 3 (residual on the locomotion prior) trained on the GPU, both short.
step train_base_cuda haul train base --dataset "$OUT/ds" --device cuda --envs "$ENVS" \
  --iterations "$ITERATIONS" --warm-start 0 --out "$OUT/run_base"
step train_residual_cuda haul train residual --dataset "$OUT/ds" --device cuda \
  --envs "$CARRY_ENVS" --iterations "$ITERATIONS" --out "$OUT/run_residual"

uv run --offline python - "$OUT" <<'PY'
import json, sys
from pathlib import Path
out = Path(sys.argv[1])
steps = [json.loads(x) for x in (out / "steps.jsonl").read_text().splitlines()]
doc = {"steps": steps}
def last_json(name):
    try:
        return json.loads((out / f"{name}.out").read_text())
    except (OSError, ValueError):
        return None
def record(run):
    try:
        r = json.loads((out / run / "haul_run.json").read_text())
    except (OSError, ValueError):
        return None
    keep = ("kind", "iterations", "env_steps", "wall_s", "curriculum_range")
    backend = (r.get("env_config") or {}).get("backend") or r.get("backend")
    return {k: r.get(k) for k in keep} | {"backend": backend}
mj = last_json("mjlab_tracking")
bench = last_json("bench_train_cuda")
doc["mjlab_tracking"] = mj
doc["bench_train_cpu"] = last_json("bench_train_cpu")
doc["bench_train_cuda"] = bench
doc["run_base"] = record("run_base")
doc["run_residual"] = record("run_residual")
if mj and bench and bench.get("train_env_steps_per_s"):
    doc["track_train_vs_mjlab_rollout"] = bench["train_env_steps_per_s"] / mj["env_steps_per_s"]
(out / "summary.json").write_text(json.dumps(doc, indent=1))
print(json.dumps(doc, indent=1))
PY
