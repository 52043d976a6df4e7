"""Skeleton presets for synthetic retargeting targets (`tall`, `short_legs`, `child`, ...).

A preset is a set of bone-length factors per role group, stored as data in
`flowcore/motion/topologies/presets.yaml`. Scaling a joint's T-pose offset by a positive factor keeps every
T-pose bone direction, so a motion's rotations stay meaningful on the preset skeleton.
"""

from __future__ import annotations

import re
from functools import lru_cache
from pathlib import Path
from typing import Mapping

import numpy as np
import yaml

from flowcore.base.errors import InputError
from flowcore.motion.skeleton import Skeleton

PRESETS_FILE = Path(__file__).resolve().parent / "topologies" / "presets.yaml"

#: role group -> roles whose joint's offset (the bone from its parent) the group scales.
GROUPS: dict[str, tuple[str, ...]] = {
    "spine": (),  # filled with spine0, spine1, ... of the skeleton at hand
    "neck_head": ("neck", "head"),
    "clavicle": ("left_shoulder", "right_shoulder", "left_arm", "right_arm"),
    "arm": ("left_elbow", "right_elbow", "left_wrist", "right_wrist"),
    "hip": ("left_hip", "right_hip"),
    "leg": ("left_knee", "right_knee", "left_ankle", "right_ankle"),
    "foot": ("left_toe", "right_toe"),
}
_SPINE = re.compile(r"^spine\d+$")


@lru_cache(maxsize=1)
def _load_presets() -> dict[str, dict[str, float]]:
    try:
        data = yaml.safe_load(PRESETS_FILE.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise InputError(f"cannot read skeleton presets: {exc}", PRESETS_FILE) from None
    presets = data.get("presets") if isinstance(data, dict) else None
    if not isinstance(presets, dict):
        raise InputError("expected a mapping `presets: {name: {group: factor}}`", PRESETS_FILE)
    out: dict[str, dict[str, float]] = {}
    for name, factors in presets.items():
        if not isinstance(factors, dict):
            raise InputError(f"preset {name!r}: expected a mapping of group -> factor", PRESETS_FILE)
        for group, f in factors.items():
            if group != "all" and group not in GROUPS:
                raise InputError(f"preset {name!r}: unknown group {group!r}; expected all or "
                                 f"{', '.join(GROUPS)}", PRESETS_FILE)
            if not isinstance(f, (int, float)) or not f > 0:
                raise InputError(f"preset {name!r}: factor for {group!r} must be a positive number, got {f!r}",
                                 PRESETS_FILE)
        out[str(name)] = {str(g): float(f) for g, f in factors.items()}
    return out


def list_presets() -> list[str]:
    """Names accepted by `skeleton_preset`, in file order."""
    return list(_load_presets())


def preset_factors(name: str) -> Mapping[str, float]:
    """The group factors of one preset."""
    presets = _load_presets()
    if name not in presets:
        raise InputError(f"unknown skeleton preset {name!r}; expected one of {', '.join(presets)}", PRESETS_FILE)
    return dict(presets[name])


def scale_groups(base: Skeleton, factors: Mapping[str, float], name: str = "") -> Skeleton:
    """`base` with each group's bones scaled by its factor, and every bone by `factors['all']`."""
    scale = np.full(base.num_joints, float(factors.get("all", 1.0)))
    for group, f in factors.items():
        if group == "all":
            continue
        if group not in GROUPS:
            raise KeyError(f"unknown bone group {group!r}; expected all or {', '.join(GROUPS)}")
        roles = [r for r in base.roles if _SPINE.match(r)] if group == "spine" else GROUPS[group]
        for role in roles:
            if role in base.roles:
                scale[base.index(role)] *= float(f)
    return base.with_offsets(base.offsets * scale[:, None], name or base.name)


def skeleton_preset(name: str, base: Skeleton | None = None) -> Skeleton:
    """Preset `name` applied to `base` (default: `flowcore.motion.topology.default_skeleton()`, the mean
    Bandai-Namco T-pose on flowreel22). Raises InputError for an unknown name."""
    if base is None:
        from flowcore.motion.topology import default_skeleton

        base = default_skeleton()
    return scale_groups(base, preset_factors(name), name=name)
