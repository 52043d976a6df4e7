#!/usr/bin/env bash
# Issue 11 ablation at equal steps (docs/RESULTS.md, "Fine-tuning on scaled-v2 features: skeleton
# augmentation"): the shipped model, and the shipped model fine-tuned for 3,000 steps on the scaled-v2
# cache without (configs/finetune_v2.yaml) and with skeleton augmentation (configs/finetune_v2_aug.yaml).
#   bash scripts/ablation_v2.sh base       # runs/base_9004: the step-9,004 model that both start from, from git
#                                          # (it was the shipped model until the plain fine-tune replaced it)
#   bash scripts/ablation_v2.sh train      # both fine-tunes, 1 process x 1 thread each (~1 h on 2 idle cores)
#   bash scripts/ablation_v2.sh eval       # retargeting (user protocol, 200 test pairs, tau_min chosen on
#                                          # 20 val pairs) and generation (394 test clips) for each
set -euo pipefail
cd "$(dirname "$0")/.."
FR=${FLOWREEL:-.venv/bin/flowreel}
BASE_COMMIT=afada04  # the last commit that shipped the step-9,004 weights
case "${1:-}" in
  base)
    mkdir -p runs/base_9004
    for f in model.safetensors model.json; do
      git show "$BASE_COMMIT:flowcore/assets/default_model/$f" > "runs/base_9004/$f"
    done ;;
  train)
    [[ -f runs/base_9004/model.safetensors ]] || "$0" base
    nice -n 10 "$FR" train --config configs/finetune_v2.yaml --resume &
    nice -n 10 "$FR" train --config configs/finetune_v2_aug.yaml --resume
    wait ;;
  eval)
    [[ -f runs/base_9004/model.safetensors ]] || "$0" base
    for m in shipped=runs/base_9004 ft_v2=runs/ft_v2 ft_v2_aug=runs/ft_v2_aug; do
      "$FR" eval retarget --checkpoint "${m#*=}" --data-root ../shared/data --out "runs/eval_ret_${m%%=*}" \
        --threads 1 --pairs 200 --val-pairs 20 --taus 0.5,0.7,0.9 --quiet
    done
    .venv/bin/python scripts/retarget_groups.py shipped=runs/eval_ret_shipped/retarget.json \
      ft_v2=runs/eval_ret_ft_v2/retarget.json ft_v2_aug=runs/eval_ret_ft_v2_aug/retarget.json \
      --out docs/results/retarget_ablation_v2.md
    "$FR" eval generation --data cache/data_v2 --evaluator runs/evaluator --checkpoint runs/ft_v2_aug \
      --label "fine-tuned, augmented" --ablation runs/ft_v2 --ablation-label "fine-tuned" \
      --out runs/eval_gen_ft --threads 1 --quiet ;;
  *) echo "usage: $0 base|train|eval" >&2; exit 2 ;;
esac
