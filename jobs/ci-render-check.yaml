# CI render check: no model needed. Imports two real mocap clips (Bandai 30 fps, Mixamo 60 fps),
# renders small videos, and builds the index and a comparison page, exercising motion loading,
# rendering, plots and pages end to end in well under a minute.
#
#   flowreel run jobs/ci-render-check.yaml --data-root ../shared/data --out-root /tmp/ci-out
version: 1
name: ci-render-check
title: CI render check
defaults:
  render: {width: 256, height: 256, filmstrip: 4, shadows: false}
tasks:
  - id: bandai-walk
    kind: import
    source: ${data_root}/bandai2/data/dataset-2_walk_normal_001.bvh.gz
    prompt: a person walks forward
    seconds: 2
  - id: mixamo-run
    kind: import
    source: ${data_root}/mixamo/Kaya/Running.bvh.gz
    prompt: a person runs
    seconds: 2
    render: {camera: fixed}
comparisons:
  - id: check
    title: Render check (Bandai vs Mixamo)
    columns: [Bandai walk, Mixamo run]
    rows:
      - [bandai-walk, mixamo-run]
