"""Retargeting baselines that need no model: Copy, Copy + foot IK and Copy + floor; the floor step.

Copy (paper Table retargeting) puts the source's local joint rotations on the target skeleton and
scales the root translation by the ratio of the two characters' hip heights (`Skeleton.hip_height`):
heights about the floor y = 0, the horizontal path about the first frame's root x/z, so that the
output starts where the source starts (as flowreel's own retargets do; the evaluation aligns the
first-frame root x/z anyway, so the error is the paper's Copy). Mixamo's own retargeter is close
to this, so it is the strongest simple baseline on same-topology pairs (reference notes sec. 6).
Copy + IK adds flowreel's post-processing (foot locking on the source's contacts, leg IK,
smoothing) on top, which removes foot skate caused by the changed leg lengths.

Copy + floor adds `keep_source_floor`: the root height is corrected so that the lowest foot joint
stands where the source's does (times the hip-height ratio) on the source's contact frames. Copied
rotations on other legs lift or sink the feet (Goblin_m +5 cm, BigVegas -5 cm against Mixamo's own
retarget), and Mixamo's retargeter keeps them on the floor; `flowcore.model.api.retarget` applies the
same step to the model's output (`floor`, defaults.RETARGET.floor), so this is the baseline that
isolates what the model adds beyond it.

All keep the source's frame count, frame rate, world position and facing, so they can sit beside
the model's outputs on comparison pages and in user studies (`method: copy | copy_ik | copy_floor`).
"""

from __future__ import annotations

import numpy as np

from flowcore.base.errors import InputError
from flowcore.motion.motion import Motion
from flowcore.motion.skeleton import Skeleton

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


def keep_source_floor(out: Motion, source: Motion) -> Motion:
    """`out` (a retarget of `source`: the same frame count and fps) with its root height corrected by
    flowcore.motion.grounding.floor_correction, so that its feet keep the source's height over the
    floor y = 0 (scaled by the hip-height ratio) on the source's contact frames. Only the root's y
    changes; rotations, the horizontal path and the contacts stay."""
    from flowcore.motion.grounding import floor_correction, lowest_foot

    if out.n_frames != source.n_frames:
        raise ValueError(f"keep_source_floor: {out.n_frames} output frames vs {source.n_frames} source frames")
    src = source if source.contacts is not None else source.with_contacts()
    dy = floor_correction(lowest_foot(src.positions(), src.skeleton.contact_joints()),
                          lowest_foot(out.positions(), out.skeleton.contact_joints()), src.contacts,
                          root_scale(source.skeleton, out.skeleton), source.fps)  # [T] cm
    root = np.array(out.root_pos, np.float64, copy=True)
    root[:, 1] += dy
    meta = dict(out.meta) | {"floor": "source", "floor_shift_cm": round(float(np.median(dy)), 2)}
    return Motion(out.skeleton, out.local_rot, root, out.fps, meta, out.contacts)


def copy_floor_retarget(source: Motion, target: Skeleton) -> Motion:
    """Copy + floor: Copy, then `keep_source_floor`."""
    out = keep_source_floor(copy_retarget(source, target), source)
    out.meta["method"] = "copy_floor"
    return out
