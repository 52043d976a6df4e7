# Map of the Bandai-Namco-Research-Motiondataset-2 rig onto flowreel22.
#
# The rig: a static `joint_Root` (zero rotation, at the origin) above Hips, 21 joints under Hips,
# every joint with 6 channels (Zrotation Xrotation Yrotation; non-root position channels constant).
# `joint_Root` is dropped: Hips becomes the root, with its world position and rotation.
#
# Spine decision (see flowreel22.yaml): Bandai has two spine joints, Spine and Chest. Chest carries the
# neck and clavicles, so it maps to flowreel22's `Spine2`; a virtual `Spine1` is inserted at the midpoint
# of the Spine->Chest bone with identity local rotation, which reproduces every world position exactly.
name: bandai
topology: flowreel22
strip_namespace: false
strip_prefixes: []
drop_static_root: joint_Root
rename:
  Hips: Hips
  Spine: Spine
  Chest: Spine2
  Neck: Neck
  Head: Head
  Shoulder_L: LeftShoulder
  UpperArm_L: LeftArm
  LowerArm_L: LeftForeArm
  Hand_L: LeftHand
  Shoulder_R: RightShoulder
  UpperArm_R: RightArm
  LowerArm_R: RightForeArm
  Hand_R: RightHand
  UpperLeg_L: LeftUpLeg
  LowerLeg_L: LeftLeg
  Foot_L: LeftFoot
  Toes_L: LeftToeBase
  UpperLeg_R: RightUpLeg
  LowerLeg_R: RightLeg
  Foot_R: RightFoot
  Toes_R: RightToeBase
insert:
  - {name: Spine1, parent: Spine, child: Spine2, fraction: 0.5}
detect:
  require: [joint_Root, Hips, Spine, Spine2, Neck, Head, LeftShoulder, LeftArm, LeftForeArm, LeftHand,
            RightShoulder, RightArm, RightForeArm, RightHand, LeftUpLeg, LeftLeg, LeftFoot, LeftToeBase,
            RightUpLeg, RightLeg, RightFoot, RightToeBase]
# Bandai offsets point along each joint's local X (Maya style): zero rotation is not a T-pose, so the
# T-pose is constructed (flowcore.motion.topology.construct_tpose): each bone is swung by the smallest rotation
# from the reference pose below onto its canonical direction (spine/neck up, arms out along +-X, legs
# down, feet forward keeping the reference's natural pitch), the pelvis and chest are turned so that
# hips and clavicles lie along +-X, and leaves (head, hands, toes) keep their reference rotation
# relative to their parent. The reference fixes the roll about each bone, which positions cannot: a
# natural standing pose swung to a T-pose has palms down and knees forward, like a Mixamo T-pose
# (from the rig's zero pose instead, the right thigh and the feet would be rolled by 70-180 degrees).
# reference: local rotations (degrees, Zrotation Xrotation Yrotation) of frame 0 of
# dataset-2_raise-up-both-hands_normal_001 on the reduced topology (without Spine1), yaw removed;
# regenerate with flowcore.motion.topology.reference_pose_from_frame(read_bvh(clip), load_map("bandai"), 0).
tpose:
  source: construct
  reference_order: ZXY
  reference:
      Hips: [89.023, -0.308, 0.895]
      Spine: [92.469, 86.934, -92.391]
      Spine2: [-1.64, 0.258, 0.161]
      Neck: [3.319, -2.031, 2.946]
      Head: [7.616, -0.701, -3.799]
      LeftShoulder: [-90.573, 1.742, -71.781]
      LeftArm: [-64.385, 40.101, -14.936]
      LeftForeArm: [8.034, 16.021, -27.078]
      LeftHand: [-1.6, 5.494, -6.299]
      RightShoulder: [87.513, 7.61, -71.84]
      RightArm: [-61.461, 40.933, -12.834]
      RightForeArm: [6.488, 12.778, -27.207]
      RightHand: [-2.68, 5.298, 0.149]
      LeftUpLeg: [-176.987, -8.479, -3.061]
      LeftLeg: [-0.053, 0.181, 16.409]
      LeftFoot: [-0.154, 4.048, -62.654]
      LeftToeBase: [-0.0, -0.0, -16.578]
      RightUpLeg: [179.159, 10.939, 179.052]
      RightLeg: [-0.048, 0.213, 13.445]
      RightFoot: [0.793, 7.329, -61.89]
      RightToeBase: [-0.005, -0.065, -19.213]
