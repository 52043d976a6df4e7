# kit21: the 21-joint chain of KIT-ML's processed joints (HumanML3D paramUtil kit_kinematic_chain
# [[0,11,12,13,14,15],[0,16,17,18,19,20],[0,1,2,3,4],[3,5,6,7],[3,8,9,10]]), MMM marker-model names.
# Index order = file order. KIT has no clavicles (the upper arms hang from the lower neck BLN, which
# carries the spine2 role) and no separate neck joint (BUN is the head); each leg ends in two foot
# joints (LMrot: the ball of the foot = toe role; LF: the toe tip, no role). Left (+X when the character
# faces +Z) is checked from the geometry of each clip by flowcore.motion.formats.kit, which swaps the
# sides of a mirrored file and says so. Convention: Y up, cm (after the unit detection).
name: kit21
joints:
  - {name: root,  parent: null, role: pelvis}
  - {name: BP,    parent: root, role: spine0}
  - {name: BT,    parent: BP,   role: spine1}
  - {name: BLN,   parent: BT,   role: spine2}
  - {name: BUN,   parent: BLN,  role: head}
  - {name: LS,    parent: BLN,  role: left_arm}
  - {name: LE,    parent: LS,   role: left_elbow}
  - {name: LW,    parent: LE,   role: left_wrist}
  - {name: RS,    parent: BLN,  role: right_arm}
  - {name: RE,    parent: RS,   role: right_elbow}
  - {name: RW,    parent: RE,   role: right_wrist}
  - {name: LH,    parent: root, role: left_hip}
  - {name: LK,    parent: LH,   role: left_knee}
  - {name: LA,    parent: LK,   role: left_ankle}
  - {name: LMrot, parent: LA,   role: left_toe}
  - {name: LF,    parent: LMrot}
  - {name: RH,    parent: root, role: right_hip}
  - {name: RK,    parent: RH,   role: right_knee}
  - {name: RA,    parent: RK,   role: right_ankle}
  - {name: RMrot, parent: RA,   role: right_toe}
  - {name: RF,    parent: RMrot}
