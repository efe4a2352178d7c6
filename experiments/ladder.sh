#!/usr/bin/env bash
# The ladder: KoopmanFlow (NFE 1), cfm (NFE 1) and fm (NFE 10) trained on the same demonstrations with
# the same budget (steps x batch) and evaluated with kf-eval, one cell per (task, method).
#   1. kf-collect the demonstrations (data/<task>.zarr, the paper's count, seeds from 1000) and held-out ones
#      to measure the fit on (data/<task>-val.zarr, seeds from 5000; skipped when present)
#   2. kf-train each method on every demonstration (runs/ladder/<task>-<method>; resumable: a cut run continues)
#   3. kf-eval the run's last checkpoint, 50 episodes from seed 100000 (results/ladder/<task>-<method>.json)
# Every stage prints how long it took here. Re-running skips finished stages, so it can be cut and resumed.
# Each cell trains a named experiment (policy/config.py): ladder-dexart-<method> on dexart tasks,
# ladder-metaworld-<method> on the others (adroit-door included), at that experiment's budget unless
# STEPS is set. Two may run at once, one per core (the experiments train one thread each: two 1-thread
# runs gave 1.3x the throughput of one 2-thread run here); a cell another one holds is skipped.
#   TASKS="metaworld-drawer-open dexart-laptop" METHODS="koopmanflow cfm fm" experiments/ladder.sh
# SEED=S (> 0) trains the same cells with kf-train --seed S:
# runs/seed<S>/<task>-<method>, results/experiments/seeds/<task>-<method>[-<instances>]-seed<S>.json; the ladder is seed 0.
set -euo pipefail
BIN=${BIN:-.venv/bin}
export MUJOCO_GL=${MUJOCO_GL:-egl} RERUN_ANALYTICS=false
TASKS=${TASKS:-"metaworld-drawer-open metaworld-door-open metaworld-button-press-topdown metaworld-plate-slide metaworld-window-open metaworld-lever-pull dexart-laptop adroit-door"}
METHODS=${METHODS:-"koopmanflow cfm fm"}
STEPS=${STEPS:-}                                         # empty: each experiment's own budget
EPISODES=${EPISODES:-50}
NICE=${NICE:-nice -n 5}
TRAIN_ARGS=${TRAIN_ARGS:-}                              # more kf-train flags, e.g. "--keep-every 1000"
SEED=${SEED:-0}
runs=runs/ladder results=results/ladder suffix=""
[ "$SEED" = 0 ] || { runs=runs/seed$SEED results=results/experiments/seeds suffix=-seed$SEED; }
mkdir -p data "$runs" "$results"

demos_for() {  # the paper's demonstration counts: 10 for MetaWorld and Adroit, 100 for DexArt
  case "$1" in dexart-*) echo 100 ;; *) echo 10 ;; esac
}
# shellcheck source=experiments/lib.sh
source "$(dirname "$0")/lib.sh"  # stage, take_lock, drop_lock
val_demos_for() {  # held-out demonstrations: they measure the fit and train nothing
  case "$1" in dexart-*) echo 10 ;; *) echo 5 ;; esac
}

for task in $TASKS; do
  data=data/${task#metaworld-}.zarr
  [ -d "$data" ] || stage "collect $task" $NICE "$BIN/kf-collect" --env "$task" --episodes "$(demos_for "$task")" \
    --out "$data" --seed 1000
  val=data/${task#metaworld-}-val.zarr
  [ -d "$val" ] || stage "collect $task (held out)" $NICE "$BIN/kf-collect" --env "$task" \
    --episodes "$(val_demos_for "$task")" --out "$val" --seed 5000
  for method in $METHODS; do
    exp=ladder-metaworld-$method; case "$task" in dexart-*) exp=ladder-dexart-$method ;; esac
    steps=(); [ -z "$STEPS" ] || steps=(--steps "$STEPS")
    run=$runs/$task-$method
    mkdir -p "$(dirname "$run")"
    if ! take_lock "$run.lock"; then  # another ladder.sh is on this cell
      echo "== skip $task $method: another ladder.sh holds it"; continue
    fi
    if [ ! -f "$run/done" ]; then
      stage "train $task $method" $NICE "$BIN/kf-train" --experiment "$exp" --data "$data" --val-data "$val" \
        ${steps[@]+"${steps[@]}"} --seed "$SEED" --name "$task-$method$suffix" --out "$run" --no-progress $TRAIN_ARGS
      touch "$run/done"
    fi
    insts=seen; case "$task" in dexart-*) insts="seen unseen" ;; esac
    for inst in $insts; do
      out=$results/$task-$method$suffix.json; iflag=()
      case "$task" in dexart-*) out=$results/$task-$method-$inst$suffix.json; iflag=(--instances "$inst") ;; esac
      [ -f "$out" ] || stage "eval $task $method $inst" $NICE "$BIN/kf-eval" --ckpt "$run" --env "$task" \
        --episodes "$EPISODES" ${iflag[@]+"${iflag[@]}"} --json "$out" --no-progress
    done
    drop_lock
  done
done
echo "ladder done: $results/"
