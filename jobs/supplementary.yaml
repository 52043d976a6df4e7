# Supplementary-video job: the paper's qualitative results as videos and side-by-side pages.
# Generation samples for several prompts, text edits of real mocap (Bandai-Namco dataset 2) with an
# edit-strength sweep, retargeting to skeleton presets, and edit + retarget at once.
# Paper settings: 100 RK4 steps, text guidance 2.0 / skeleton 1.0 for generation, 1.5 / 3.5 for edits.
#
#   flowreel run jobs/supplementary.yaml --jobs 2 --data-root ../shared/data
version: 1
name: supplementary
title: Supplementary video material
defaults:
  steps: 100
  solver: rk4
  seed: 0
  render: {width: 640, height: 480, filmstrip: 8, camera: follow}

tasks:
  # 1. Generation: three samples per prompt (seeds 0, 1, 2).
  - id: gen-walk-circle
    kind: generate
    prompt: a person walks in a circle
    seconds: 6
    samples: 3
  - id: gen-jump
    kind: generate
    prompt: a person jumps forward twice
    seconds: 4
    samples: 3
  - id: gen-wave
    kind: generate
    prompt: a person waves with the right hand
    seconds: 4
    samples: 3

  # 2. Editing real mocap: a Bandai walk (30 fps), its first 5 seconds.
  - id: mocap-walk
    kind: import
    source: ${data_root}/bandai2/data/dataset-2_walk_normal_001.bvh.gz
    prompt: a person walks forward
    seconds: 5
    method: mocap
  - id: edit-elderly
    kind: edit
    source: mocap-walk
    prompt: an elderly person walks forward slowly, bent over
    sweep:
      tau_min: [0.05, 0.1, 0.2, 0.3]
  - id: edit-wave-while-walking
    kind: edit
    source: mocap-walk
    prompt: a person walks forward while waving with the right hand
    tau_min: 0.1
  # The real elderly walk from the same dataset, for reference.
  - id: mocap-elderly
    kind: import
    source: ${data_root}/bandai2/data/dataset-2_walk_elderly_001.bvh.gz
    prompt: an elderly person walks forward
    seconds: 5
    method: mocap

  # 3. Retargeting the mocap walk to every skeleton preset.
  - id: retarget
    kind: retarget
    source: mocap-walk
    sweep:
      target_skeleton: [tall, short, short_legs, long_legs, long_arms, short_arms, child, wide]

  # 4. Edit and retarget at once.
  - id: edit-retarget-child
    kind: edit_retarget
    source: mocap-walk
    prompt: a person walks forward happily, skipping
    target_skeleton: child

comparisons:
  - id: generation
    title: Text-to-motion samples (three seeds per prompt)
    columns: [seed 0, seed 1, seed 2]
    rows:
      - [gen-walk-circle]
      - [gen-jump]
      - [gen-wave]
  - id: editing
    title: Editing real motion capture
    columns: [Source (mocap), "tau_min 0.05", "tau_min 0.1", "tau_min 0.2", "tau_min 0.3", Real elderly walk]
    rows:
      - {label: elderly, cells: [mocap-walk, edit-elderly, mocap-elderly]}
  - id: editing-local
    title: A local edit (add an arm wave)
    columns: [Source, Edited]
    rows:
      - [mocap-walk, edit-wave-while-walking]
  - id: retargeting
    title: Retargeting to skeleton presets
    columns: [tall, short, short legs, long legs, long arms, short arms, child, wide]
    rows:
      - {label: Bandai walk, cells: [retarget]}
  - id: edit-and-retarget
    title: Editing and retargeting at once
    columns: [Source, Edited + child skeleton]
    rows:
      - [mocap-walk, edit-retarget-child]

# The supplementary video itself (docs/VIDEO.md): one H.264 MP4 with chapters, WebVTT captions, a
# poster and a contact sheet, within the venue's size limit and anonymous for double-blind review.
# `flowreel run` builds it after the pages; `flowreel video jobs/supplementary.yaml` rebuilds it alone
# (a changed caption re-encodes that section only).
videos:
  - id: supplementary          # -> out/supplementary/videos/supplementary.mp4
    size: [1920, 1080]
    fps: 30
    max_mb: 100
    anonymous: true
    transition: cut
    sections:
      - {kind: title, text: "Unified conditional flow", subtitle: "Supplementary video", seconds: 3}
      - {kind: text, text: "Text-to-motion samples (three seeds per prompt)", seconds: 2}
      - {kind: comparison, comparison: generation, caption: "Three samples for each prompt"}
      - {kind: text, text: "Editing real motion capture", seconds: 2}
      - {kind: sweep, task: edit-elderly, source: true, caption: "Edit strength tau_min: later starts stay closer to the source"}
      - {kind: comparison, comparison: editing-local, caption: "A local edit: the legs keep the source's steps"}
      - {kind: text, text: "Retargeting", seconds: 2}
      - {kind: gallery, task: mocap-walk, targets: [retarget], caption: "One motion, many bodies"}
      - {kind: clip, task: edit-retarget-child, caption: "Edited and retargeted at once"}
