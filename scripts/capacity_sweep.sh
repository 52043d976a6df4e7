#!/usr/bin/env bash
# Issue 11: model capacity at equal CPU time (configs/capacity.yaml: 20 CPU-minutes of training loop each,
# from scratch, skeleton augmentation), then validation loss and retargeting per size.
#   bash scripts/capacity_sweep.sh [train|eval|all]     (default all; training resumes where it stopped)
# d = channels per joint token (d_hidden = 22 d): 4, 8 (the shipped size), 16. Two trainings run side
# by side (one thread each); the budget is process CPU time, so other jobs slow them but do not
# change what each size gets.
set -euo pipefail
cd "$(dirname "$0")/.."
FLOWREEL=${FLOWREEL:-.venv/bin/flowreel}
what=${1:-all}
train() {  # d
  nice -n 5 "$FLOWREEL" train --config configs/capacity.yaml --resume \
    "model_overrides.d_hidden=$((22 * $1))" "out=runs/capacity/d$1" > "runs/capacity/d$1.log" 2>&1
}
if [[ $what == train || $what == all ]]; then
  mkdir -p runs/capacity
  train 4 & train 8 & wait
  train 16
fi
if [[ $what == eval || $what == all ]]; then
  for d in 4 8 16; do
    "$FLOWREEL" eval retarget --checkpoint "runs/capacity/d$d" --data-root ../shared/data --out "runs/capacity/eval_d$d" \
      --threads 1 --pairs 60 --val-pairs 20 --taus 0.5,0.7,0.9 --quiet
  done
  .venv/bin/python scripts/capacity_table.py runs/capacity
fi
