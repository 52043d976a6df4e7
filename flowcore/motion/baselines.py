"""Retargeting baselines that need no model: Copy and Copy + foot IK.

Copy (paper Table retargeting) puts the source's local joint rotations on the target skeleton and
scales the root translation by the ratio of the two characters' hip heights (`Skeleton.hip_height`):
heights about the floor y = 0, the horizontal path about the first frame's root x/z, so that the
output starts where the source starts (as flowreel's own retargets do; the evaluation aligns the
first-frame root x/z anyway, so the error is the paper's Copy). Mixamo's own retargeter is close
to this, so it is the strongest simple baseline on same-topology pairs (reference notes sec. 6).
Copy + IK adds flowreel's post-processing (foot locking on the source's contacts, leg IK,
smoothing) on top, which removes foot skate caused by the changed leg lengths.

Both keep the source's frame count, frame rate, world position and facing, so they can sit beside
the model's outputs on comparison pages and in user studies (`method: copy | copy_ik`).
"""

from __future__ import annotations

import numpy as np

from flowcore.base.errors import InputError
from flowcore.motion.motion import Motion
from flowcore.motion.skeleton import Skeleton

METHODS = ("flow", "copy", "copy_ik")  # retarget methods: the model's FlowEdit transport, then the baselines


def root_scale(source: Skeleton, target: Skeleton) -> float:
    """Ratio of T-pose hip heights, target / source: how Copy scales the root translation."""
    return target.hip_height() / source.hip_height()


def copy_retarget(source: Motion, target: Skeleton) -> Motion:
    """Copy: the source's local rotations on `target`, root translation times `root_scale`
    (exactly the source motion when `target` is the source skeleton). Contacts: the source's."""
    if tuple(target.joint_names) != tuple(source.skeleton.joint_names):
        raise InputError(f"Copy needs the same topology: {target.name!r} vs {source.skeleton.name!r}")
    ratio = root_scale(source.skeleton, target)
    root = np.asarray(source.root_pos, np.float64)
    start = root[0] * [1.0, 0.0, 1.0]
    root = root * ratio + start * (1.0 - ratio)  # [T, 3] cm: y about the floor, x/z about the start (exact at 1)
    meta = dict(source.meta) | {"task": "retarget", "method": "copy", "skeleton": target.name, "root_scale": ratio}
    return Motion(target, np.array(source.local_rot, copy=True), root, source.fps, meta,
                  None if source.contacts is None else np.array(source.contacts, copy=True))


def copy_ik_retarget(source: Motion, target: Skeleton) -> Motion:
    """Copy + foot IK: Copy, then foot locking on the (source's) contacts, leg IK and smoothing."""
    from flowcore.motion.postprocess import postprocess_motion

    src = source if source.contacts is not None else source.with_contacts()
    out = postprocess_motion(copy_retarget(src, target))
    out.meta["method"] = "copy_ik"
    return out


def baseline_retarget(method: str, source: Motion, target: Skeleton) -> Motion:
    """Dispatch `copy` / `copy_ik` (the model-free entries of METHODS)."""
    if method == "copy":
        return copy_retarget(source, target)
    if method == "copy_ik":
        return copy_ik_retarget(source, target)
    raise InputError(f"unknown baseline retarget method {method!r}; expected copy or copy_ik")
