# Synthetic target skeletons for retargeting experiments: bone-length scalings of a base skeleton
# (default: the flowreel22 default skeleton in flowreel22.yaml). T-pose directions are kept; each
# factor multiplies the T-pose offset of every joint in the group (the bone from its parent to it).
#
# Groups (by role; joints without a role follow `all` only):
#   spine   : spine0.. (pelvis -> spine joints)     neck_head : neck, head
#   clavicle: left/right_shoulder, left/right_arm (spine top -> clavicle -> shoulder joint)
#   arm     : left/right_elbow, left/right_wrist (upper arm and forearm lengths)
#   hip     : left/right_hip (pelvis width)          leg : left/right_knee, left/right_ankle
#   foot    : left/right_toe
# `all` multiplies every bone (applied on top of the group factors).
presets:
  tall:       {all: 1.15}
  short:      {all: 0.85}
  short_legs: {leg: 0.75, foot: 0.9}
  long_legs:  {leg: 1.25, foot: 1.05}
  long_arms:  {arm: 1.3}
  short_arms: {arm: 0.72}
  # child: ~62% of the adult size with relatively shorter legs and arms, a relatively longer
  # neck/head segment and narrower clavicles and pelvis.
  child:      {all: 0.62, leg: 0.88, arm: 0.92, neck_head: 1.2, clavicle: 0.9, hip: 0.9, foot: 0.9}
  # wide: broad shoulders and pelvis (lateral bones only).
  wide:       {clavicle: 1.4, hip: 1.45}
