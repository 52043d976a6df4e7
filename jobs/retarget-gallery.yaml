# Retargeting gallery: one source motion onto every skeleton preset and onto the shared Mixamo
# characters, next to Mixamo's own version of the same motion on each character (ground truth).
# Character targets are folders (${data_root}/mixamo/<Char>; the T-pose comes from
# ${data_root}/mixamo/tpose/<Char>.bvh.gz). The retargets use the defaults users get
# (flowcore/base/defaults.py RETARGET: empty text, w_skel 0.8, tau_min 0.9, 5 steps, the floor step);
# the last comparison sweeps the paper's start steps (tau_min 0.05..0.4) on one character.
#
#   flowreel run jobs/retarget-gallery.yaml --data-root ../shared/data
version: 1
name: retarget-gallery
title: Retargeting gallery
defaults:
  render: {width: 384, height: 384, filmstrip: 6}

tasks:
  - id: source
    kind: import
    source: "${data_root}/mixamo/Aj/Catwalk Walk.bvh.gz"
    prompt: a person walks like a model on a catwalk
    seconds: 4
    label: Aj (source)
    method: mocap

  # Onto every skeleton preset.
  - id: preset
    kind: retarget
    source: source
    sweep:
      target_skeleton: [tall, short, short_legs, long_legs, long_arms, short_arms, child, wide]

  # Onto the other Mixamo characters (labelled by character; comparisons name one as "to-char[Kaya]").
  - id: to-char
    kind: retarget
    source: source
    sweep:
      target_skeleton:
        - ${data_root}/mixamo/BigVegas
        - ${data_root}/mixamo/Goblin_m
        - ${data_root}/mixamo/Kaya
        - ${data_root}/mixamo/Mremireh_m
        - ${data_root}/mixamo/Vampire_m

  # Mixamo's own retarget of the same motion on each character, for comparison.
  - {id: gt-bigvegas, kind: import, source: "${data_root}/mixamo/BigVegas/Catwalk Walk.bvh.gz", seconds: 4, method: mixamo, label: BigVegas (Mixamo)}
  - {id: gt-goblin, kind: import, source: "${data_root}/mixamo/Goblin_m/Catwalk Walk.bvh.gz", seconds: 4, method: mixamo, label: Goblin_m (Mixamo)}
  - {id: gt-kaya, kind: import, source: "${data_root}/mixamo/Kaya/Catwalk Walk.bvh.gz", seconds: 4, method: mixamo, label: Kaya (Mixamo)}
  - {id: gt-mremireh, kind: import, source: "${data_root}/mixamo/Mremireh_m/Catwalk Walk.bvh.gz", seconds: 4, method: mixamo, label: Mremireh_m (Mixamo)}
  - {id: gt-vampire, kind: import, source: "${data_root}/mixamo/Vampire_m/Catwalk Walk.bvh.gz", seconds: 4, method: mixamo, label: Vampire_m (Mixamo)}

  # The model-free baselines on the same pair (flowcore.motion.baselines; `method: copy | copy_ik | copy_floor`
  # loads no model), and ours without the floor step. Pages and studies show the baselines as methods
  # `copy` / `copy_ik` / `copy_floor` beside `ours`.
  # On Goblin_m, the held-out character, where copied rotations lift the feet about 5 cm off the floor.
  - {id: goblin-copy, kind: retarget, source: source, target_skeleton: "${data_root}/mixamo/Goblin_m", method: copy, label: Goblin_m (Copy)}
  - {id: goblin-copy-ik, kind: retarget, source: source, target_skeleton: "${data_root}/mixamo/Goblin_m", method: copy_ik, label: Goblin_m (Copy + IK)}
  - {id: goblin-copy-floor, kind: retarget, source: source, target_skeleton: "${data_root}/mixamo/Goblin_m", method: copy_floor, label: Goblin_m (Copy + floor)}
  - {id: goblin-no-floor, kind: retarget, source: source, target_skeleton: "${data_root}/mixamo/Goblin_m", floor: false, label: "Goblin_m (ours, floor step off)"}

  # A sweep of the start step (tau_min) for one character, as in the paper's retargeting sweep.
  - id: kaya-sweep
    kind: retarget
    source: source
    target_skeleton: ${data_root}/mixamo/Kaya
    sweep:
      tau_min: [0.05, 0.1, 0.2, 0.3, 0.4]

comparisons:
  - id: presets
    title: Skeleton presets
    columns: [Source, tall, short, short legs, long legs, long arms, short arms, child, wide]
    rows:
      - [source, preset]
  - id: characters
    title: Mixamo characters (ours vs Mixamo's retarget)
    columns: [Source (Aj), Ours, Mixamo]
    rows:
      - {label: BigVegas, cells: [source, "to-char[BigVegas]", gt-bigvegas]}
      - {label: Goblin_m, cells: [source, "to-char[Goblin_m]", gt-goblin]}
      - {label: Kaya, cells: [source, "to-char[Kaya]", gt-kaya]}
      - {label: Mremireh_m, cells: [source, "to-char[Mremireh_m]", gt-mremireh]}
      - {label: Vampire_m, cells: [source, "to-char[Vampire_m]", gt-vampire]}
  - id: baselines
    title: Ours vs the Copy baselines on Goblin_m
    description: >-
      Same source and target; Copy puts the source's rotations on Goblin_m (root scaled by hip height),
      Copy + IK adds foot locking and leg IK, Copy + floor the floor step that ours applies by default
      (the feet stand where the source's stand); the last ours column has the floor step off.
    columns: [Source (Aj), Ours, Ours (floor step off), Copy, Copy + IK, Copy + floor, Mixamo]
    rows:
      - [source, "to-char[Goblin_m]", goblin-no-floor, goblin-copy, goblin-copy-ik, goblin-copy-floor, gt-goblin]
  - id: start-step
    title: Start step sweep on Kaya
    columns: ["tau_min 0.05", "0.1", "0.2", "0.3", "0.4", Mixamo]
    rows:
      - [kaya-sweep, gt-kaya]
