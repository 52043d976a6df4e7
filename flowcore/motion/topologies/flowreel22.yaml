# flowreel22: the canonical topology of flowreel's default model.
#
# It is the 22-joint core that every Mixamo rig shares (Hips, three spine joints, neck, head, and
# per side clavicle/upper arm/forearm/hand and thigh/shin/foot/toe). Both shared datasets map onto it:
#   * Mixamo (mixamo.yaml): exactly, by stripping name prefixes and pruning every other joint
#     (fingers, hair, sleeves, the zero-offset `Pelvis`, `*_split` twist helpers, end joints).
#   * Bandai-Namco (bandai.yaml): 21 joints under Hips with ONE spine joint fewer (Spine, Chest).
#     Spine decision: Bandai `Chest` (the joint that carries neck and clavicles) becomes `Spine2`,
#     and a virtual `Spine1` is inserted at the midpoint of the Spine->Chest bone with identity local
#     rotation. This reproduces every Bandai world position exactly (no information is invented or
#     lost); the price is that Spine1's local rotation is always identity on Bandai data, while Mixamo
#     data distributes the spine bend over three joints. Dropping a Mixamo spine joint instead would
#     lose real motion on Mixamo and change world positions.
#
# Joint order is the index order (parents come first). `role` names are those of flowcore.motion.skeleton.
# Convention: Y up, character faces +Z, its left is +X; offsets in cm, in the T-pose.
name: flowreel22
joints:
  - {name: Hips,          parent: null,          role: pelvis}
  - {name: Spine,         parent: Hips,          role: spine0}
  - {name: Spine1,        parent: Spine,         role: spine1}
  - {name: Spine2,        parent: Spine1,        role: spine2}
  - {name: Neck,          parent: Spine2,        role: neck}
  - {name: Head,          parent: Neck,          role: head}
  - {name: LeftShoulder,  parent: Spine2,        role: left_shoulder}
  - {name: LeftArm,       parent: LeftShoulder,  role: left_arm}
  - {name: LeftForeArm,   parent: LeftArm,       role: left_elbow}
  - {name: LeftHand,      parent: LeftForeArm,   role: left_wrist}
  - {name: RightShoulder, parent: Spine2,        role: right_shoulder}
  - {name: RightArm,      parent: RightShoulder, role: right_arm}
  - {name: RightForeArm,  parent: RightArm,      role: right_elbow}
  - {name: RightHand,     parent: RightForeArm,  role: right_wrist}
  - {name: LeftUpLeg,     parent: Hips,          role: left_hip}
  - {name: LeftLeg,       parent: LeftUpLeg,     role: left_knee}
  - {name: LeftFoot,      parent: LeftLeg,       role: left_ankle}
  - {name: LeftToeBase,   parent: LeftFoot,      role: left_toe}
  - {name: RightUpLeg,    parent: Hips,          role: right_hip}
  - {name: RightLeg,      parent: RightUpLeg,    role: right_knee}
  - {name: RightFoot,     parent: RightLeg,      role: right_ankle}
  - {name: RightToeBase,  parent: RightFoot,     role: right_toe}

# default_skeleton: the Bandai-Namco T-pose (mean over 264 clips; all clips share one skeleton, only the
# Hips OFFSET differs), built by bandai.yaml; used as the base of skeleton presets, so that no data is
# needed at run time. T-pose offsets in cm, parent frame (= world frame in the T-pose).
default_skeleton:
  name: bandai_mean
  offsets:
    Hips:          [0.0000, 0.0000, 0.0000]
    Spine:         [0.0000, 15.7357, 0.0000]
    Spine1:        [0.0000, 4.4969, 0.0000]
    Spine2:        [0.0000, 4.4969, 0.0000]
    Neck:          [0.0000, 16.3773, 0.0000]
    Head:          [0.0000, 6.4567, 0.0000]
    LeftShoulder:  [4.9804, 12.9942, -0.2427]
    LeftArm:       [5.3481, 0.0000, 0.0000]
    LeftForeArm:   [24.3286, 0.0000, 0.0000]
    LeftHand:      [22.2916, 0.0000, 0.0000]
    RightShoulder: [-4.9804, 12.9945, -0.2427]
    RightArm:      [-5.3481, 0.0000, 0.0000]
    RightForeArm:  [-24.3289, 0.0000, 0.0000]
    RightHand:     [-22.2915, 0.0000, 0.0000]
    LeftUpLeg:     [6.4694, -2.1925, 0.0000]
    LeftLeg:       [0.0000, -39.0811, 0.0000]
    LeftFoot:      [0.0000, -40.9854, 0.0000]
    LeftToeBase:   [0.0000, -7.5065, 9.0452]
    RightUpLeg:    [-6.4694, -2.1925, 0.0000]
    RightLeg:      [0.0000, -39.0811, 0.0000]
    RightFoot:     [0.0000, -40.9854, 0.0000]
    RightToeBase:  [0.0000, -7.5039, 9.0473]
