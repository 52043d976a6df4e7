#!/usr/bin/env bash
# Reproduce docs/RESULTS.md: every table there comes from one of the stages below, with exactly these
# arguments. Stages run in the order given (default: the three evaluations of the shipped model,
# which need `data` and `evaluator` first, and `ablation` for the ablation row):
#
#   bash scripts/results.sh data evaluator ablation generation retarget edit   # everything, ~2.5 h
#   bash scripts/results.sh retarget                                           # one table
#
# Stages
#   data        flowreel data build (the cache of ../shared/data; ~2-3 min)
#   evaluator   the text-motion retrieval evaluator, trained on the train split (~13 min)
#   default     continue training the default model (configs/default.yaml, resumable; Ctrl-C stops
#               it with a checkpoint; copy runs/default/checkpoint to flowcore/assets/default_model)
#   ablation    the no-joint-attention ablation: the default config with joint_attention=false,
#               ABLATION_STEPS steps (default 3376, the step of the first shipped model, so the
#               two compare at equal training; ~30 min on 2 idle cores; resumable)
#   generation  paper Table gen: real / ours / ablation / nearest-neighbour rows
#   retarget    paper Table retargeting, user protocol (Mixamo BVH pairs scored as delivered): Copy,
#               Copy + IK and Copy + floor on all 703 test pairs, ours on 200 (tau_min chosen on 20 val pairs)
#   edit        editing proxies: 24 edits, FlowEdit over tau_min vs regenerate vs inpainting
#   ablation-retarget
#               retargeting of the ablation and of the first shipped model (step 3,376, restored from
#               git history at commit dd138e1) at equal training, old cache protocol: 64 test / 24
#               val pairs, 4 start steps, no presets; writes docs/results/retarget_step3376_{joint_attention,ablation}.*
#
# Outputs: docs/results/<table>.{md,json} (+ edit_tradeoff.png); models under runs/ (git-ignored).
# Environment: CHECKPOINT (default: the shipped model), DATA (cache/data_v2), THREADS (2).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh >/dev/null
# shellcheck disable=SC1091
. .venv/bin/activate

DATA=${DATA:-cache/data_v2}
CHECKPOINT=${CHECKPOINT:-flowcore/assets/default_model}
THREADS=${THREADS:-2}
ABLATION=runs/ablation_no_joint_attention
ABLATION_STEPS=${ABLATION_STEPS:-3376}
OUT=docs/results

need() {  # need PATH WHAT STAGE
    [ -e "$1" ] || { echo "results.sh: $1 is missing ($2); run the '$3' stage first" >&2; exit 2; }
}

stage() {
    echo "== $1 ($(date -u +%H:%M:%S) UTC)"
    case "$1" in
    data)
        flowreel data build --data-root ../shared/data --out "$DATA" ;;
    evaluator)
        need "$DATA/summary.json" "data cache" data
        flowreel eval train-evaluator --data "$DATA" --out runs/evaluator --threads "$THREADS" ;;
    default)
        need "$DATA/summary.json" "data cache" data
        flowreel train --config configs/default.yaml --nproc 2 --resume ;;
    ablation)
        need "$DATA/summary.json" "data cache" data
        flowreel train --config configs/default.yaml --nproc 2 --resume --out "$ABLATION" \
            model_overrides.joint_attention=false steps="$ABLATION_STEPS" ;;
    generation)
        need runs/evaluator/evaluator.safetensors "retrieval evaluator" evaluator
        need "$ABLATION/checkpoint/model.safetensors" "ablation model" ablation
        flowreel eval generation --checkpoint "$CHECKPOINT" --ablation "$ABLATION/checkpoint" \
            --ablation-label "ours, no joint attention" --evaluator runs/evaluator --data "$DATA" \
            --out "$OUT" --threads "$THREADS" ;;
    retarget)
        # the user protocol: BVH pairs scored as delivered (old cache protocol: add --protocol cache --data "$DATA")
        flowreel eval retarget --checkpoint "$CHECKPOINT" --data-root ../shared/data --out "$OUT" \
            --threads "$THREADS" --pairs 200 --val-pairs 20 --taus 0.5,0.7,0.9 ;;
    edit)
        need runs/evaluator/evaluator.safetensors "retrieval evaluator" evaluator
        flowreel eval edit --checkpoint "$CHECKPOINT" --evaluator runs/evaluator --data "$DATA" \
            --out "$OUT" --threads "$THREADS" --limit 24 ;;
    ablation-retarget)
        need "$ABLATION/checkpoint/model.safetensors" "ablation model" ablation
        mkdir -p runs/default_step3376
        for f in model.safetensors model.json; do
            git show "dd138e1:flowcore/assets/default_model/$f" > "runs/default_step3376/$f.tmp"
            mv "runs/default_step3376/$f.tmp" "runs/default_step3376/$f"
        done
        for pair in "joint_attention runs/default_step3376" "ablation $ABLATION/checkpoint"; do
            set -- $pair
            flowreel eval retarget --protocol cache --checkpoint "$2" --data "$DATA" --out "runs/eval_retarget_$1" \
                --threads "$THREADS" --limit 64 --val-limit 24 --taus 0.1,0.2,0.4,0.7 --presets ""
            for ext in md json; do cp "runs/eval_retarget_$1/retarget_cache.$ext" "$OUT/retarget_step3376_$1.$ext"; done
        done ;;
    *)
        echo "results.sh: unknown stage '$1' (data evaluator default ablation generation retarget edit ablation-retarget)" >&2
        exit 2 ;;
    esac
}

[ $# -gt 0 ] || set -- generation retarget edit
for s in "$@"; do stage "$s"; done
