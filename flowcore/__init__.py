"""flowcore: the unified conditional rectified flow for motion generation, editing and retargeting.

Modules (one concept each): rotations, kinematics, bvh, skeleton, topology, motion, contacts, features,
data, textenc, model, flow, flowedit, train, checkpoint, postprocess, metrics, jobs, runner.
`flowcore` may import `renderer`, never the other way round (only the job runner and the render
commands do).
"""

__version__ = "0.1.0"
