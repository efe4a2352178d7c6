#!/usr/bin/env bash
# Budget and seeds before any verdict: how the spread between training seeds shrinks as the budget
# grows. KoopmanFlow and cfm (the ladder's MetaWorld recipes, 10 demonstrations, alpha 0.8) on two
# MetaWorld tasks off the ladder's ceiling, at training seeds 0, 1, 2 and 1500 / 4000 / 8000 steps
# x 128; each run's last checkpoint evaluated by kf-eval on 50 episodes from seed 100000
# (experiments/cells.sh). The validation MSE's windows and noise come from a fixed seed of their own
# (policy/train.py), so it compares across seeds. The ladder's budget is then the smallest at which
# the seed spread is below the difference it has to resolve.
#   experiments/budget_seeds.sh & experiments/budget_seeds.sh &   # two lanes, one thread each; cells are locked
# Runs in runs/budget/, results in results/budget/<task>-<experiment>-seed<S>-steps<N>.json; resumable.
set -euo pipefail
TASKS=${TASKS:-"metaworld-plate-slide metaworld-lever-pull"}
METHODS=${METHODS:-"koopmanflow cfm"}
SEEDS=${SEEDS:-"0 1 2"}
BUDGETS=${BUDGETS:-"1500 4000 8000"}
cells=""
for steps in $BUDGETS; do  # the cheap budgets first, so that a cut session leaves whole rows
  for task in $TASKS; do
    for seed in $SEEDS; do
      for m in $METHODS; do cells="$cells ladder-metaworld-$m@$task@$seed@$steps"; done
    done
  done
done
GROUP=budget CELLS="$cells" exec "$(dirname "$0")/cells.sh"
