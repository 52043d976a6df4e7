"""Layer 2, the model: the feature representation x = [x_gen ; x_ret] and S (features), the
rectified-flow transformer (transformer), the frozen text encoder and its prompt cache (textenc),
checkpoints (checkpoint), the samplers and multi-condition CFG (flow), FlowEdit transport (flowedit)
and the inference API that generate / edit / retarget go through (api).

May import `flowcore.base` and `flowcore.motion`; never `renderer`.
"""
