# Sourced by the catalog scripts: catalog_refs PREFIX SEED EPISODES makes (or resumes)
# one dataset of each catalog kind's recipe, datasets/PREFIX_<kind>, and leaves their
# --dataset arguments in the array CATALOG_DATA. CATALOG_TRAIN holds the training
# settings the catalog run and its equal-budget baselines share; each script names its
# own training episode length (--episode-s).
KINDS=(scaffold_frame cross_brace walk_board scaffold_tube ladder pipe_with_fitting plywood_sheet)
catalog_refs() {
  local prefix=$1 seed=$2 episodes=$3 k ds
  CATALOG_DATA=()
  for k in "${KINDS[@]}"; do
    ds="datasets/${prefix}_$k"
    if [ ! -f "$ds/meta/haul.json" ]; then
      local more=(); [ -d "datasets/.${prefix}_$k.haul-work" ] && more=(--resume)
      uv run haul generate "datasets/${k}_carry.toml" --episodes "$episodes" --seed "$seed" \
        --out "$ds" "${more[@]}"
    fi
    CATALOG_DATA+=(--dataset "$ds")
  done
}
CATALOG_TRAIN=(--envs 42 --threads 2 --mass-target 5 --path-boost 0.8
  --grip-penalty 1 --anchor-pos-weight 2 --curriculum-failure 0.5 --max-path-error 1.0
  --object-weight scaffold_frame=1.5 --object-weight scaffold_tube=2 --arm-limit-cap 0.9)
