#!/usr/bin/env bash
# Issue 25: the judge figures that decide whether a model ships (docs/RESULTS.md "v3"). One model per call:
#   bash scripts/eval_model.sh NAME [CHECKPOINT]     (CHECKPOINT default: the shipped default model)
# writes runs/eval_model/NAME/{bandai2,new,turns}/judge.{json,md}. Needs cache/data_v3
# (`flowreel data build --data-root ../shared/data --out cache/data_v3`). The judge is fitted on the real
# train-split takes of the cache only and scores held-out test takes beside the generations.
#   bandai2: the existing figures (Bandai-2's 10 contents x 7 styles, canonical phrasings): no regression
#   new:     Bandai-1's contents x five styles (canonical phrasings; some content+style pairs are in no data)
#   turns:   the turn prompts in phrasings held out of training, 2 seeds (turn 45-135 deg the asked way)
# NO_NN=1 skips the nearest-neighbour retrieval rows (the same for every model: run them once).
set -euo pipefail
cd "$(dirname "$0")/.."
name=${1:?usage: eval_model.sh NAME [CHECKPOINT]}
ck=()
[ $# -ge 2 ] && ck=(--checkpoint "$2")
out=runs/eval_model/$name
data=${DATA:-cache/data_v3}
fr=(.venv/bin/flowreel eval judge --data "$data" "${ck[@]}" --quiet ${NO_NN:+--no-nn})
B2C=walk,walk-turn-left,walk-turn-right,run,wave-both-hands,wave-left-hand,wave-right-hand,raise-up-both-hands,raise-up-left-hand,raise-up-right-hand
B2S=active,elderly,exhausted,feminine,masculine,normal,youthful
NEWC=walk-back,walk-left,walk-right,dash,bow,bye,byebye,guide,call,respond,punch,kick,slash,dance-short
NEWS=normal,happy,sad,angry,proud
"${fr[@]}" --out "$out/bandai2" --contents "$B2C" --styles "$B2S"
"${fr[@]}" --out "$out/new" --contents "$NEWC" --styles "$NEWS" --no-loo
"${fr[@]}" --out "$out/turns" --contents walk-turn-left,walk-turn-right --styles "$B2S" --phrasing heldout --seeds 2 --no-loo --no-nn
echo "eval_model: $out"
