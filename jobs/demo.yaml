# The demo job: generate a walk, edit it with text, retarget it to other skeletons, compare the
# results on one page and package a small A/B user study.
#
#   flowreel run jobs/demo.yaml          # prints out/demo/index.html
#
# Runs on the shipped default (CPU) model at the job defaults (flowcore/base/defaults.py, chosen by
# measurement: docs/RESULTS.md "Speed"), 384x384 videos. Every key is documented in docs/JOBS.md.
version: 1
name: demo
title: flowreel demo
description: >-
  One generated walk, edited with text (FlowEdit, two edit strengths), retargeted to a taller and
  to a child-sized skeleton (beside the Copy baseline), and edited and retargeted at once; and a
  deliberately floating clip, which the pages flag.

defaults:
  model: default            # the shipped model; or a checkpoint folder / model.safetensors path
  seed: 0
  render: {width: 384, height: 384, filmstrip: 6}

tasks:
  - id: walk
    kind: generate
    prompt: a person walks forward
    seconds: 4

  # Text edits of the generated walk. tau_min sets the edit strength (later start = closer to the source).
  - id: walk-tired
    kind: edit
    source: walk            # source_prompt defaults to the source task's prompt
    prompt: a person walks forward in an exhausted way
    tau_min: 0.1
    label: exhausted (tau_min 0.1)
  - id: walk-tired-strong
    kind: edit
    source: walk
    prompt: a person walks forward in an exhausted way
    tau_min: 0.3
    method: strong-edit     # a second "method" for the demo study
    label: exhausted (tau_min 0.3)
  - id: walk-energetic
    kind: edit
    source: walk
    prompt: a person walks forward energetically
    tau_min: 0.1
    label: energetic (tau_min 0.1)
  - id: walk-energetic-strong
    kind: edit
    source: walk
    prompt: a person walks forward energetically
    tau_min: 0.3
    method: strong-edit
    label: energetic (tau_min 0.3)

  # Retargeting to skeleton presets (empty text on both FlowEdit branches, w_skel 0.8).
  - id: walk-tall
    kind: retarget
    source: walk
    target_skeleton: tall
    label: retargeted (tall)
  - id: walk-child
    kind: retarget
    source: walk
    target_skeleton: child
    label: retargeted (child)
  - id: walk-child-copy
    kind: retarget
    source: walk
    target_skeleton: child
    method: copy            # the model-free baseline, beside ours on the page
    label: Copy baseline (child)
  - id: walk-tired-child
    kind: edit_retarget
    source: walk
    prompt: a person walks forward in an exhausted way
    target_skeleton: child
    label: exhausted + child skeleton

  # A deliberately floating motion: the demo walk raised 25 cm (jobs/assets/walk-floating.bvh). The
  # floor stays at y = 0, so it floats on its video, and its cell and run.json carry a warning.
  - id: walk-floating
    kind: import
    source: assets/walk-floating.bvh
    prompt: a person walks forward
    label: raised 25 cm (floor check)

comparisons:
  - id: overview
    title: Generate, edit, retarget
    columns: [Generated, Edited, Retargeted, Edited and retargeted]
    rows:
      - {label: a person walks forward, cells: [walk, walk-tired, walk-tall, walk-tired-child]}
  - id: retarget-vs-copy
    title: Retargeting against the Copy baseline
    columns: [Source, Ours (child), Copy (child)]
    rows:
      - {label: a person walks forward, cells: [walk, walk-child, walk-child-copy]}
  - id: floor-check
    title: Floor check (the floor is y = 0 in every video; feet off it are flagged)
    columns: [Generated, Raised 25 cm]
    rows:
      - {label: a person walks forward, cells: [walk, walk-floating]}
  - id: edit-strength
    title: Edit strength (tau_min)
    columns: [Source, tau_min 0.1, tau_min 0.3]
    rows:
      - {label: in an exhausted way, cells: [walk, walk-tired, walk-tired-strong]}
      - {label: energetically, cells: [walk, walk-energetic, walk-energetic-strong]}

study:
  id: edit-strength
  title: Which edit is better?
  instructions: Each pair shows two edits of the source motion. Judge them against the target text.
  sets: 2
  seed: 1
  items:
    - {source: walk, a: walk-tired, b: walk-tired-strong}
    - {source: walk, a: walk-energetic, b: walk-energetic-strong}

# A short supplementary video of the demo (docs/VIDEO.md): a title card and two comparisons, 720p,
# ~10 s. `flowreel run` builds it after the pages (out/demo/videos/demo.mp4 with chapters, WebVTT,
# poster and contact sheet); `flowreel video jobs/demo.yaml` rebuilds it alone.
videos:
  - id: demo
    size: [1280, 720]
    fps: 30
    max_mb: 10
    sections:
      - {kind: title, text: "flowreel demo", subtitle: "Generate, edit, retarget", seconds: 2}
      - {kind: comparison, comparison: overview, caption: "One walk: generated, edited, retargeted, and both at once"}
      - {kind: comparison, comparison: retarget-vs-copy, caption: "Retargeting to a child: ours beside the Copy baseline"}
