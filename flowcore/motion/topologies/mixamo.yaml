# Map of Mixamo rigs (any character, any prefix) onto flowreel22.
#
# Every joint whose name (after stripping the prefix) is not a flowreel22 joint is pruned: fingers,
# hair, hats, sleeves, capes, facial joints, end joints (HeadTop_End, *Toe_End), the zero-offset
# `Pelvis` between Hips and the thighs, and the `Spine1_split` / `LeftShoulder_split` twist helpers of
# some characters. Pruning keeps the global rotation of every kept joint and re-derives its local
# rotation relative to the nearest kept ancestor (flowcore.motion.topology.apply_topology); the kept joints'
# T-pose offsets come from the rest pose.
#
# T-pose: Mixamo rigs are built in a T-pose (zero rotation = arms along +-X, legs down, toes to +Z,
# character facing +Z), and each character's rest file `tpose/{Character}.bvh.gz` carries that rest
# skeleton (its HIERARCHY equals the header of every motion file of that character). `tpose.source:
# zero` keeps the zero-rotation rest pose as the identity pose. The frames stored in the rest files are
# NOT a T-pose (an arms-down idle: upper arms ~80 degrees below horizontal in frame 0), so they are not
# used; see flowcore.motion.topology.character_skeleton.
name: mixamo
topology: flowreel22
# Namespaces such as `mixamorig:`, `newVegas:` (anything up to the last ':') are removed, then these
# literal prefixes if a name still starts with one (some exporters write `mixamorig_Hips`).
strip_namespace: true
strip_prefixes: ["mixamorig_", "mixamorig", "mixamo_"]
# source name (after stripping) -> flowreel22 name; names equal to a flowreel22 joint map to themselves.
rename: {}
insert: []
drop_static_root: null
# Used by detect_rig(): a BVH is a Mixamo rig when, after stripping, all of these joints exist.
detect:
  require: [Hips, Spine, Spine1, Spine2, Neck, Head, LeftShoulder, LeftArm, LeftForeArm, LeftHand,
            RightShoulder, RightArm, RightForeArm, RightHand, LeftUpLeg, LeftLeg, LeftFoot, LeftToeBase,
            RightUpLeg, RightLeg, RightFoot, RightToeBase]
tpose:
  source: zero
