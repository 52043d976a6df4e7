"""Layer 1, the motion core: skeletons, rotations, kinematics, BVH in and out, topologies and
skeleton presets, the Motion clip, foot contacts, post-processing, up-axis and floor handling, and
the model-free retargeting baselines (Copy, Copy + IK).

Knows nothing of the network. May import `flowcore.base` only; never `renderer`.
Data: `topologies/*.yaml` (joint sets, rig maps, skeleton presets).
"""
