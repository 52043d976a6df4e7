"""Which topology map a BVH gets: the user's map file, else the built-in map its joint names match
(flowcore.motion.topology: bandai, mixamo), else the automatic humanoid map (flowcore.motion.rigmap),
else a clear refusal. Above both modules, so that neither imports the other's caller."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from flowcore.base.errors import InputError
from flowcore.motion.rigmap import resolve_auto
from flowcore.motion.topology import BUILTIN_MAPS, TopologyMap, _bvh_names, detect_rig, load_map, load_topology

if TYPE_CHECKING:
    from flowcore.motion.bvh import BVH


def resolve_map(bvh: "BVH", topology: str | None = None, map_file: str | Path | None = None) -> TopologyMap:
    """The map to use: `map_file` if given, else the built-in map detected for `bvh` (targeting
    `topology`), else the automatic map. Raises InputError naming the file when the rig is not
    recognised."""
    if map_file is not None:
        tmap = load_map(map_file)
        if topology is not None and load_topology(topology).name != load_topology(tmap.topology).name:
            raise InputError(f"map targets topology {tmap.topology}, not {topology}", map_file)
        return tmap
    name = detect_rig(bvh, topology)
    if name is None:  # any humanoid: the automatic map, or a clear refusal
        names = _bvh_names(bvh)
        return resolve_auto(bvh, topology, f"no built-in map ({', '.join(BUILTIN_MAPS)}) matches its joints "
                                           f"({', '.join(names[:12])}{', ...' if len(names) > 12 else ''})")
    return load_map(name)
