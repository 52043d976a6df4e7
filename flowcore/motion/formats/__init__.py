"""Motion file formats in and out: one registry (`registry.py`), one small module per format.

    from flowcore.motion.formats import read_motions, read_motion, write_motion
    members = read_motions("results.npy")            # MDM: one Loaded per sample, prompt attached
    m = read_motion("012314.npy", format="auto")      # HumanML3D joints -> Motion (rotations fitted by IK)
    write_motion(m, "walk.bvh")                        # by suffix; format="humanml3d-263" etc. to force

A format module registers itself at import (`register(Format(...))`); the modules in BUILTIN are
imported here, those missing from a checkout are skipped (optional formats). docs/FORMATS.md has the table.
"""

from __future__ import annotations

import importlib
import importlib.util

from flowcore.motion.formats.registry import (Format, Guess, JointClip, Member, Probe, ReadOptions,  # noqa: F401
                                              formats, get_format, register)

#: Format modules, in registration order (flowreel's own first: they win ties on a suffix).
BUILTIN = ("native", "humanml3d", "features263", "kit", "mdm", "smpl", "gltf")

for _mod in BUILTIN:
    _name = f"{__name__}.{_mod}"
    if importlib.util.find_spec(_name) is not None:
        importlib.import_module(_name)

from flowcore.motion.formats.load import Loaded, read_motion, read_motions, write_motion  # noqa: E402,F401
