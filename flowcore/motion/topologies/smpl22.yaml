# Map of the SMPL 22-joint body chain (HumanML3D, MDM, T2M-GPT, MoMask joints; the first 22 SMPL joints)
# onto flowreel22. The two trees are the same shape joint for joint (pelvis with two hips and a spine of
# three, the neck and both clavicles on the third spine joint, no extra joints), so the map is a renaming:
# no joint is pruned or inserted. Used by flowcore.motion.ikfit to put position-only SMPL-22 clips on
# flowreel22, and by BVH files exported with SMPL joint names (their T-pose constructed from roles).
# SMPL index order (HumanML3D paramUtil t2m_kinematic_chain, parents
# [-1,0,0,0,1,2,3,4,5,6,7,8,9,9,9,12,13,14,16,17,18,19]) is the order of `rename` below.
name: smpl22
topology: flowreel22
strip_namespace: true
strip_prefixes: []
rename:
  pelvis: Hips
  left_hip: LeftUpLeg
  right_hip: RightUpLeg
  spine1: Spine
  left_knee: LeftLeg
  right_knee: RightLeg
  spine2: Spine1
  left_ankle: LeftFoot
  right_ankle: RightFoot
  spine3: Spine2
  left_foot: LeftToeBase
  right_foot: RightToeBase
  neck: Neck
  left_collar: LeftShoulder
  right_collar: RightShoulder
  head: Head
  left_shoulder: LeftArm
  right_shoulder: RightArm
  left_elbow: LeftForeArm
  right_elbow: RightForeArm
  left_wrist: LeftHand
  right_wrist: RightHand
insert: []
drop_static_root: null
detect:
  require: [pelvis, left_hip, right_hip, spine1, spine2, spine3, neck, head, left_collar, right_collar,
            left_shoulder, right_shoulder, left_elbow, right_elbow, left_wrist, right_wrist,
            left_knee, right_knee, left_ankle, right_ankle, left_foot, right_foot]
tpose:
  source: construct
