#!/usr/bin/env bash
# Train and evaluate named experiments (policy/config.py EXPERIMENTS; `kf-train --help` lists them), one
# cell per EXPERIMENT@TASK@SEED[@STEPS] (STEPS: another budget than the experiment's, in the run's name), the
# way the ladder does: every demonstration trains (the paper's
# counts: 100 for dexart, 10 otherwise, from seed 1000; held-out ones from seed 5000 measure the fit),
# the run's last checkpoint is evaluated by kf-eval on 50 episodes from seed 100000 (dexart: seen and
# unseen instances). Runs in runs/<GROUP>/<cell>, results in results/<GROUP>/<cell>[-seen|-unseen].json, the cell
# being [TASK-]EXPERIMENT-seedSEED[-stepsSTEPS] (TASK where the experiment's name does not hold it).
# Resumable: a cell whose results exist is skipped (its run folder may be gone), a finished stage is skipped, a cut training run continues; two lanes may run at once
# (cells are locked), each with one training thread.
#   GROUP=h16 CELLS="h16-dexart-bucket-koopmanflow@dexart-bucket@0 h16-metaworld-hammer-cfm@metaworld-hammer@0" experiments/cells.sh
set -euo pipefail
BIN=${BIN:-.venv/bin}
export MUJOCO_GL=${MUJOCO_GL:-egl} RERUN_ANALYTICS=false OMP_NUM_THREADS=1
GROUP=${GROUP:?set GROUP, the folder under runs/ and results/}
CELLS=${CELLS:?set CELLS, e.g. "h16-dexart-bucket-cfm@dexart-bucket@0"}
EPISODES=${EPISODES:-50}
WORKERS=${WORKERS:-1}
NICE=${NICE:-nice -n 10}
# shellcheck source=experiments/lib.sh
source "$(dirname "$0")/lib.sh"  # stage, take_lock, wait_lock, drop_lock
mkdir -p data "runs/$GROUP" "results/$GROUP"

demos() { case "$1" in dexart-*) echo "${2:-100}" ;; *) echo "${3:-10}" ;; esac; }
collect() {  # collect TASK: its demonstrations and held-out ones, once (a lock for two lanes)
  local task=$1 data=data/${1#metaworld-}.zarr val=data/${1#metaworld-}-val.zarr
  wait_lock "data/.$task.lock"
  [ -d "$data" ] || stage "collect $task" $NICE "$BIN/kf-collect" --env "$task" --episodes "$(demos "$task")" \
    --out "$data" --seed 1000 --no-progress --workers 2
  [ -d "$val" ] || stage "collect $task (held out)" $NICE "$BIN/kf-collect" --env "$task" \
    --episodes "$(demos "$task" 10 5)" --out "$val" --seed 5000 --no-progress
  drop_lock
}

for cell in $CELLS; do
  IFS=@ read -r exp task seed steps <<< "$cell"
  name=$exp-seed$seed stepflag=()
  case "$exp" in *"${task#*-}"*) ;; *) name=$task-$name ;; esac  # a generic recipe: the task in the name
  if [ -n "$steps" ]; then name=$name-steps$steps stepflag=(--steps "$steps"); fi
  run=runs/$GROUP/$name
  insts=""; case "$task" in dexart-*) insts="seen unseen" ;; esac
  missing=0
  for inst in ${insts:-none}; do
    out=results/$GROUP/$name.json; [ "$inst" = none ] || out=results/$GROUP/$name-$inst.json
    [ -f "$out" ] || missing=1
  done
  if [ "$missing" = 0 ]; then echo "== skip $name: its results are in results/$GROUP/"; continue; fi
  collect "$task"
  if ! take_lock "$run.lock"; then echo "== skip $name: another lane holds it"; continue; fi
  if [ ! -f "$run/done" ]; then
    stage "train $name" $NICE "$BIN/kf-train" --data "data/${task#metaworld-}.zarr" \
      --val-data "data/${task#metaworld-}-val.zarr" --experiment "$exp" --seed "$seed" --name "$task" \
      ${stepflag[@]+"${stepflag[@]}"} --out "$run" --no-progress
    touch "$run/done"
  fi
  for inst in ${insts:-none}; do
    out=results/$GROUP/$name.json iflag=()
    [ "$inst" = none ] || { out=results/$GROUP/$name-$inst.json; iflag=(--instances "$inst"); }
    [ -f "$out" ] || stage "eval $name $inst" $NICE "$BIN/kf-eval" --ckpt "$run" --env "$task" \
      --episodes "$EPISODES" ${iflag[@]+"${iflag[@]}"} --workers "$WORKERS" --json "$out" --no-progress
  done
  drop_lock
done
echo "cells: lane done (results/$GROUP/)"
