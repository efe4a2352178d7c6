#!/usr/bin/env bash
# Ablations of KoopmanFlow on one task, one training seed, the ladder's budget (steps x batch) and
# evaluation (kf-eval, 50 episodes from seed 100000, NFE 1, the run's last checkpoint):
#   full          the default (the ladder's KoopmanFlow cell: its run is reused when present)
#   dec           with L_decoupled at the paper's lambda_dec 0.5 (off in `small`; skipped when the
#                 earlier default's run results/experiments/ablation/<task>-dec05-full.json, the same config, exists)
#   mlp_readout   the HKFFN replaced by an MLP readout of similar size
#   no_reg        without L_reg
#   no_ct         without L_CT (the CT slice trains as FM)
#   dmd_advance   the DMD readout K_loc z_tau (the paper's literal form)
#   dmd_identity  no DMD (K_loc = I)
# and the NFE sweep 2, 5, 10 of the full run (NFE 1 is its own row). Runs in runs/ablation/<task>-<variant>, results in
# results/experiments/ablation/<task>-<variant>.json (nfe<K> for the sweep). Resumable: finished stages are skipped.
# Each variant is a named experiment (policy/config.py): ablation-<variant>, or ablation-dexart-<variant>
# on a dexart task (its state noise), at STEPS, the task's ladder budget.
#   TASK=metaworld-lever-pull STEPS=1500 experiments/ablations.sh
#   TASK=dexart-laptop STEPS=4000 experiments/ablations.sh
set -euo pipefail
BIN=${BIN:-.venv/bin}
export MUJOCO_GL=${MUJOCO_GL:-egl} RERUN_ANALYTICS=false
TASK=${TASK:-metaworld-lever-pull}
STEPS=${STEPS:-1500}
EPISODES=${EPISODES:-50}
VARIANTS=${VARIANTS:-"full dec mlp_readout no_reg no_ct dmd_advance dmd_identity"}
NFES=${NFES-"2 5 10"}  # NFE 1 is the full row itself
NICE=${NICE:-nice -n 5}
data=data/${TASK#metaworld-}.zarr val=data/${TASK#metaworld-}-val.zarr  # as the ladder: every demo trains
for d in "$data" "$val"; do
  [ -d "$d" ] || { echo "no demonstrations at $d: run experiments/ladder.sh for $TASK first (it collects them)"; exit 2; }
done
mkdir -p runs/ablation results/experiments/ablation
inst=(); case "$TASK" in dexart-*) inst=(--instances seen) ;; esac

# shellcheck source=experiments/lib.sh
source "$(dirname "$0")/lib.sh"  # stage
family=""; case "$TASK" in dexart-*) family=dexart- ;; esac

for v in $VARIANTS; do
  run=runs/ablation/$TASK-$v
  if [ "$v" = dec ] && [ -f "results/experiments/ablation/$TASK-dec05-full.json" ]; then
    echo "== skip $TASK dec: results/experiments/ablation/$TASK-dec05-full.json is that configuration"; continue
  fi
  if [ "$v" = full ] && [ -f "runs/ladder/$TASK-koopmanflow/done" ] && [ ! -e "$run" ]; then
    ln -s "../ladder/$TASK-koopmanflow" "$run"  # the ladder's cell is the full model at this budget
  fi
  if [ ! -f "$run/done" ]; then
    stage "train $TASK $v" $NICE "$BIN/kf-train" --experiment "ablation-$family$v" --data "$data" --val-data "$val" \
      --steps "$STEPS" --name "$TASK-$v" --out "$run" --no-progress
    touch "$run/done"
  fi
  out=results/experiments/ablation/$TASK-$v.json
  ladder_out=results/ladder/$TASK-koopmanflow.json; case "$TASK" in dexart-*) ladder_out=results/ladder/$TASK-koopmanflow-seen.json ;; esac
  if [ "$v" = full ] && [ -L "$run" ] && [ -f "$ladder_out" ] && [ ! -f "$out" ]; then
    cp "$ladder_out" "$out"  # the ladder's evaluation of the same checkpoint with the same seeds
  fi
  [ -f "$out" ] || stage "eval $TASK $v" $NICE "$BIN/kf-eval" --ckpt "$run" --env "$TASK" --episodes "$EPISODES" \
    ${inst[@]+"${inst[@]}"} --json "$out" --no-progress
done
for k in $NFES; do
  out=results/experiments/ablation/$TASK-full-nfe$k.json
  [ -f "$out" ] || stage "eval $TASK full NFE $k" $NICE "$BIN/kf-eval" --ckpt "runs/ablation/$TASK-full" --env "$TASK" \
    --episodes "$EPISODES" --nfe "$k" ${inst[@]+"${inst[@]}"} --json "$out" --no-progress
done
echo "ablations done: results/experiments/ablation/"
