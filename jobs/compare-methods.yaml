# Method comparison: several methods' files for the same six prompts, side by side on one page and in
# a blinded A/B study, as a supplementary video or a paper's study would show them (issue 22).
#
# Each method is a folder of files in the format that system writes; flowreel reads them all
# (docs/FORMATS.md), fits rotations to the joint positions, and renders every method on the same
# floor (y = 0) at the same scale, one colour per method:
#   capture   real motion capture (Bandai-Namco dataset 2, BVH)
#   method-a  MDM's results.npy: one file, six samples (`member: N` picks sample N; its text is the prompt)
#   method-b  HumanML3D joints .npy [T, 22, 3] (T2M-GPT / MoMask style), one file per prompt
#   method-c  HumanML3D 263-dim features .npy [T, 263], one file per prompt
# The files under compare-methods/ are stand-ins made from other styles of the same capture
# (scripts/make_compare_fixtures.py; CC BY-NC data, so generated, not committed): put your own
# systems' outputs there (or point `source` at them) and rename the methods.
#
#   python scripts/make_compare_fixtures.py --data-root ../shared/data
#   flowreel run jobs/compare-methods.yaml --data-root ../shared/data
#   # page: out/compare-methods/compare/methods.html; study: out/compare-methods/study/methods-study/
#
# The `onto-kaya` comparison retargets method-b's walk (HumanML3D joints) onto the Mixamo character
# Kaya with the model (flow) and with the copy baseline: the frames keep the file's 20 fps and count.
version: 1
name: compare-methods
title: Text-to-motion methods, side by side
description: >-
  Three methods' outputs for the same six prompts beside real capture. Files in MDM, HumanML3D-joints
  and 263-feature formats, read by flowreel; one floor, one scale, one colour per method.
defaults:
  render:
    width: 320
    height: 320
    filmstrip: 0
    camera: fixed
    poster_frame: middle
    colors: {capture: '#000000', method-a: '#E69F00', method-b: '#009E73', method-c: '#CC79A7', ours: '#0072B2', copy_floor: '#D55E00'}

tasks:
  # capture: the real performances (normal style), at most 3 s like the methods' clips
  - {id: cap-walk, kind: import, source: "${data_root}/bandai2/data/dataset-2_walk_normal_001.bvh.gz", prompt: a person walks forward, seconds: 3, method: capture, label: capture}
  - {id: cap-run, kind: import, source: "${data_root}/bandai2/data/dataset-2_run_normal_001.bvh.gz", prompt: a person runs forward, seconds: 3, method: capture, label: capture}
  - {id: cap-turn-left, kind: import, source: "${data_root}/bandai2/data/dataset-2_walk-turn-left_normal_001.bvh.gz", prompt: a person walks and turns left, seconds: 3, method: capture, label: capture}
  - {id: cap-wave-both, kind: import, source: "${data_root}/bandai2/data/dataset-2_wave-both-hands_normal_001.bvh.gz", prompt: a person waves with both hands, seconds: 3, method: capture, label: capture}
  - {id: cap-raise-both, kind: import, source: "${data_root}/bandai2/data/dataset-2_raise-up-both-hands_normal_001.bvh.gz", prompt: a person raises both hands, seconds: 3, method: capture, label: capture}
  - {id: cap-wave-right, kind: import, source: "${data_root}/bandai2/data/dataset-2_wave-right-hand_normal_001.bvh.gz", prompt: a person waves with the right hand, seconds: 3, method: capture, label: capture}

  # method-a: MDM results.npy, one member per sample (text in the file; stated here for the page)
  - {id: a-walk, kind: import, source: compare-methods/method-a/results.npy, member: 0, format: mdm, prompt: a person walks forward, method: method-a, label: method A}
  - {id: a-run, kind: import, source: compare-methods/method-a/results.npy, member: 1, format: mdm, prompt: a person runs forward, method: method-a, label: method A}
  - {id: a-turn-left, kind: import, source: compare-methods/method-a/results.npy, member: 2, format: mdm, prompt: a person walks and turns left, method: method-a, label: method A}
  - {id: a-wave-both, kind: import, source: compare-methods/method-a/results.npy, member: 3, format: mdm, prompt: a person waves with both hands, method: method-a, label: method A}
  - {id: a-raise-both, kind: import, source: compare-methods/method-a/results.npy, member: 4, format: mdm, prompt: a person raises both hands, method: method-a, label: method A}
  - {id: a-wave-right, kind: import, source: compare-methods/method-a/results.npy, member: 5, format: mdm, prompt: a person waves with the right hand, method: method-a, label: method A}

  # method-b: HumanML3D joints, 20 fps
  - {id: b-walk, kind: import, source: compare-methods/method-b/walk.npy, format: humanml3d, prompt: a person walks forward, method: method-b, label: method B}
  - {id: b-run, kind: import, source: compare-methods/method-b/run.npy, format: humanml3d, prompt: a person runs forward, method: method-b, label: method B}
  - {id: b-turn-left, kind: import, source: compare-methods/method-b/turn-left.npy, format: humanml3d, prompt: a person walks and turns left, method: method-b, label: method B}
  - {id: b-wave-both, kind: import, source: compare-methods/method-b/wave-both.npy, format: humanml3d, prompt: a person waves with both hands, method: method-b, label: method B}
  - {id: b-raise-both, kind: import, source: compare-methods/method-b/raise-both.npy, format: humanml3d, prompt: a person raises both hands, method: method-b, label: method B}
  - {id: b-wave-right, kind: import, source: compare-methods/method-b/wave-right.npy, format: humanml3d, prompt: a person waves with the right hand, method: method-b, label: method B}

  # method-c: HumanML3D 263-dim features (joints recovered as HumanML3D's recover_from_ric does)
  - {id: c-walk, kind: import, source: compare-methods/method-c/walk.npy, format: humanml3d-263, prompt: a person walks forward, method: method-c, label: method C}
  - {id: c-run, kind: import, source: compare-methods/method-c/run.npy, format: humanml3d-263, prompt: a person runs forward, method: method-c, label: method C}
  - {id: c-turn-left, kind: import, source: compare-methods/method-c/turn-left.npy, format: humanml3d-263, prompt: a person walks and turns left, method: method-c, label: method C}
  - {id: c-wave-both, kind: import, source: compare-methods/method-c/wave-both.npy, format: humanml3d-263, prompt: a person waves with both hands, method: method-c, label: method C}
  - {id: c-raise-both, kind: import, source: compare-methods/method-c/raise-both.npy, format: humanml3d-263, prompt: a person raises both hands, method: method-c, label: method C}
  - {id: c-wave-right, kind: import, source: compare-methods/method-c/wave-right.npy, format: humanml3d-263, prompt: a person waves with the right hand, method: method-c, label: method C}

  # a HumanML3D-joints clip onto a Mixamo character: the model, and the copy baseline
  - {id: b-walk-kaya, kind: retarget, source: b-walk, target_skeleton: "${data_root}/mixamo/Kaya", label: method B on Kaya (flow)}
  - {id: b-walk-kaya-copy, kind: retarget, source: b-walk, target_skeleton: "${data_root}/mixamo/Kaya", method: copy_floor, label: method B on Kaya (copy_floor)}

comparisons:
  - id: methods
    title: Same prompts, four sources
    description: One row per prompt; every cell on the same floor (y = 0) at the same camera distance.
    columns: [capture (BVH), method A (MDM results.npy), method B (HumanML3D joints), method C (263 features)]
    rows:
      - {label: a person walks forward, cells: [cap-walk, a-walk, b-walk, c-walk]}
      - {label: a person runs forward, cells: [cap-run, a-run, b-run, c-run]}
      - {label: a person walks and turns left, cells: [cap-turn-left, a-turn-left, b-turn-left, c-turn-left]}
      - {label: a person waves with both hands, cells: [cap-wave-both, a-wave-both, b-wave-both, c-wave-both]}
      - {label: a person raises both hands, cells: [cap-raise-both, a-raise-both, b-raise-both, c-raise-both]}
      - {label: a person waves with the right hand, cells: [cap-wave-right, a-wave-right, b-wave-right, c-wave-right]}
  - id: onto-kaya
    title: HumanML3D joints onto a Mixamo character
    columns: [method B (HumanML3D joints), Kaya (flow), Kaya (copy_floor)]
    rows:
      - [b-walk, b-walk-kaya, b-walk-kaya-copy]

study:
  id: methods-study
  title: Which motion fits the text better?
  instructions: >-
    Each page shows a sentence and two motions, A and B. For every question choose the motion that
    fits better.
  criteria:
    - {id: accuracy, label: Text, question: "Which motion better matches the sentence?"}
    - {id: quality, label: Naturalness, question: "Which motion looks more natural?"}
  sets: 2
  seed: 22
  render: {caption: prompt}
  attention: {repeat: true, obvious: true, criteria: [quality]}
  items:
    - {a: a-walk, b: b-walk}
    - {a: b-run, b: c-run}
    - {a: c-turn-left, b: a-turn-left}
    - {a: a-wave-both, b: cap-wave-both}
    - {a: b-raise-both, b: cap-raise-both}
    - {a: c-wave-right, b: cap-wave-right}
