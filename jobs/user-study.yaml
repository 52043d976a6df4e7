# User-study job (paper Sec. Perceptual Evaluation): A/B pairs judged on source preservation, edit
# accuracy and overall quality, in several survey sets with attention checks.
#
# "ours" = FlowEdit on the source; the baseline here is regeneration from the fused prompt (source
# description + requested change, as the paper does for MoMask++), which this project can produce.
# To compare against another system, bring its outputs in with `kind: import` and `method: <name>`.
#
#   flowreel run jobs/user-study.yaml --data-root ../shared/data
#   # give participants out/user-study/study/edit-study/participant/ (zip it); keep private/ to yourself
#   flowreel study analyze responses/*.json --key out/user-study/study/edit-study/private/key.json --out results/
version: 1
name: user-study
title: Motion editing user study
defaults:
  steps: 100
  edit: {tau_min: 0.1, w_src: 1.5, w_tgt: 3.5}
  render: {width: 480, height: 480, filmstrip: 0}

tasks:
  # Sources: real motion capture (Bandai-Namco dataset 2), 4 seconds each.
  - {id: src-walk, kind: import, source: "${data_root}/bandai2/data/dataset-2_walk_normal_001.bvh.gz", prompt: a person walks forward, seconds: 4, method: source}
  - {id: src-run, kind: import, source: "${data_root}/bandai2/data/dataset-2_run_normal_001.bvh.gz", prompt: a person runs forward, seconds: 4, method: source}
  - {id: src-wave, kind: import, source: "${data_root}/bandai2/data/dataset-2_wave-both-hands_normal_001.bvh.gz", prompt: a person waves with both hands, seconds: 4, method: source}
  - {id: src-turn, kind: import, source: "${data_root}/bandai2/data/dataset-2_walk-turn-left_normal_001.bvh.gz", prompt: a person walks and turns left, seconds: 4, method: source}

  # Ours: FlowEdit.
  - {id: ours-walk, kind: edit, source: src-walk, prompt: a person walks forward with a limp}
  - {id: ours-run, kind: edit, source: src-run, prompt: a person runs forward with the arms raised}
  - {id: ours-wave, kind: edit, source: src-wave, prompt: a person waves with the left hand only}
  - {id: ours-turn, kind: edit, source: src-turn, prompt: "a person walks and turns left, tired"}

  # Baseline: regenerate from the fused prompt (same length as the source).
  - {id: regen-walk, kind: generate, prompt: a person walks forward with a limp, seconds: 4, method: regenerate}
  - {id: regen-run, kind: generate, prompt: a person runs forward with the arms raised, seconds: 4, method: regenerate}
  - {id: regen-wave, kind: generate, prompt: a person waves with the left hand only, seconds: 4, method: regenerate}
  - {id: regen-turn, kind: generate, prompt: "a person walks and turns left, tired", seconds: 4, method: regenerate}

study:
  id: edit-study
  title: Motion editing study
  instructions: >-
    Each page shows a source motion and two edited versions, A and B. The target text describes the
    change that was asked for. For every question choose the version that fits better.
  criteria: [preservation, accuracy, quality]   # the defaults; or {id, label, question} entries
  sets: 3
  seed: 2024
  attention: {repeat: true, obvious: true, criteria: [quality]}
  items:
    - {source: src-walk, a: ours-walk, b: regen-walk}
    - {source: src-run, a: ours-run, b: regen-run}
    - {source: src-wave, a: ours-wave, b: regen-wave}
    - {source: src-turn, a: ours-turn, b: regen-turn}
