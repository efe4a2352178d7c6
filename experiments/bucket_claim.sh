#!/usr/bin/env bash
# The paper's dexart-bucket claim at its own protocol, pre-registered (docs/benchmarks.md#the-papers-bucket-claim-pre-registered):
# KoopmanFlow NFE 1 against cfm NFE 1 at training seeds 0, 1, 2, each evaluated seen and unseen on 50
# episodes from seed 100000 (300 episodes per method), and at seed 0 two ablations beside them:
# small:mlp_readout (HKFFN -> MLP) and KoopmanFlow with K_loc = I (model.dmd_step=identity).
# Recipe: the bundled policy's (100 demos from seed 1000, model.alpha=0.8, train.state_noise=0.15),
# 4000 x 128, held-out MSE on 10 demos from seed 5000, the last checkpoint evaluated.
#   experiments/bucket_claim.sh & experiments/bucket_claim.sh &    # two lanes, one thread each; cells are locked
# Runs in runs/bucket-claim/<cell>, results in results/bucket-claim/<cell>-{seen,unseen}.json.
# Re-running skips finished stages; a cut training run resumes.
set -euo pipefail
BIN=${BIN:-.venv/bin}
export MUJOCO_GL=${MUJOCO_GL:-egl} RERUN_ANALYTICS=false OMP_NUM_THREADS=1
STEPS=${STEPS:-}  # empty: the experiments' own 4000
EPISODES=${EPISODES:-50}
NICE=${NICE:-nice -n 10}
CELLS=${CELLS:-"koopmanflow-seed0 cfm-seed0 koopmanflow-seed1 cfm-seed1 koopmanflow-seed2 cfm-seed2 mlp_readout-seed0 dmd_identity-seed0"}
runs=runs/bucket-claim results=results/bucket-claim
data=data/dexart-bucket.zarr val=data/dexart-bucket-val.zarr
# shellcheck source=experiments/lib.sh
source "$(dirname "$0")/lib.sh"  # stage, take_lock, wait_lock, drop_lock
mkdir -p data "$runs" "$results"

wait_lock data/.dexart-bucket.lock  # one lane collects, the other waits (the lock cells.sh takes for this task)
[ -d "$data" ] || stage "collect dexart-bucket" $NICE "$BIN/kf-collect" --env dexart-bucket --episodes 100 \
  --out "$data" --seed 1000 --workers 2
[ -d "$val" ] || stage "collect dexart-bucket (held out)" $NICE "$BIN/kf-collect" --env dexart-bucket \
  --episodes 10 --out "$val" --seed 5000
drop_lock

for cell in $CELLS; do
  method=${cell%-seed*} seed=${cell##*-seed}
  steps=(); [ -z "$STEPS" ] || steps=(--steps "$STEPS")
  run=$runs/$cell
  if ! take_lock "$run.lock"; then echo "== skip $cell: another lane holds it"; continue; fi
  if [ ! -f "$run/done" ]; then
    stage "train $cell" $NICE "$BIN/kf-train" --experiment "bucket-claim-$method" --data "$data" --val-data "$val" \
      ${steps[@]+"${steps[@]}"} --seed "$seed" --name dexart-bucket --out "$run" --no-progress
    touch "$run/done"
  fi
  for inst in seen unseen; do
    out=$results/$cell-$inst.json
    [ -f "$out" ] || stage "eval $cell $inst" $NICE "$BIN/kf-eval" --ckpt "$run" --env dexart-bucket \
      --episodes "$EPISODES" --instances "$inst" --json "$out" --no-progress
  done
  drop_lock
done
echo "bucket claim: lane done ($results/)"
