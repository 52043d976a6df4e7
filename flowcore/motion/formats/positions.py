"""Shared by the joint-position formats (HumanML3D joints, 263 features, KIT, MDM): the user's
fps / up / scale applied to an array, a `JointClip` out; and the way back, a Motion's joints in the
SMPL-22 order (metres) for the writers.

Units: files hold metres (HumanML3D, MDM) or millimetres (KIT); a JointClip holds cm, Y up.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from flowcore.base.errors import InputError
from flowcore.motion.formats.hml_math import SMPL22_NAMES, SMPL22_PARENTS
from flowcore.motion.formats.registry import JointClip, ReadOptions


def orient(pos: np.ndarray, up: str, path: Path) -> tuple[np.ndarray, str]:
    """(positions Y up, the up axis used). `up`: "auto"/"y" keep Y up (these formats' convention;
    auto does not guess here), "z" converts Z-up data: (x, y, z) -> (x, z, -y)."""
    up = (up or "auto").lower()
    if up in ("auto", "y"):
        return pos, "y"
    if up == "z":
        return np.stack([pos[..., 0], pos[..., 2], -pos[..., 1]], axis=-1), "z"
    raise InputError(f"up must be auto, y or z, got {up!r}", path)


def joint_clip(pos: np.ndarray, path: Path, opt: ReadOptions, *, fps: float, cm_per_unit: float,
               skeleton: str, names=SMPL22_NAMES, parents=SMPL22_PARENTS, assumed: dict | None = None
               ) -> tuple[JointClip, dict]:
    """A JointClip (cm, Y up) from file positions [T, J, 3] and the facts to put in meta.
    `cm_per_unit`: the format's unit in cm (100 for metres); `opt.scale` multiplies on top (a file in
    another unit than the format's); `opt.fps` overrides the format's frame rate."""
    scale = 1.0 if opt.scale is None else float(opt.scale)
    if not (np.isfinite(scale) and scale > 0):
        raise InputError(f"scale must be a positive number, got {opt.scale}", path)
    rate = float(opt.fps) if opt.fps is not None else float(fps)
    if not (np.isfinite(rate) and 1.0 <= rate <= 1000.0):
        raise InputError(f"fps must be 1 to 1000, got {rate:g}", path)
    pos, up = orient(np.asarray(pos, np.float64), opt.up, path)
    meta = {"assumed": {"fps": rate, "up": up, "cm_per_unit": cm_per_unit * scale, **(assumed or {})}}
    return JointClip(pos * (cm_per_unit * scale), tuple(names), tuple(parents), rate, skeleton), meta


def smpl22_joints_m(motion: Any, path: Path | None = None) -> np.ndarray:
    """[T, 22, 3] metres, Y up, SMPL-22 order, of a Motion on flowreel22 joint names (any flowreel22
    motion, including SMPL-22 fits). InputError for other skeletons."""
    from flowcore.motion.topology import load_map

    rename = load_map("smpl22").rename
    names = motion.skeleton.joint_names
    missing = [rename[n] for n in SMPL22_NAMES if rename[n] not in names]
    if missing:
        raise InputError(f"motion on skeleton {motion.skeleton.name!r} lacks flowreel22 joints {missing[:5]}: "
                         "HumanML3D / SMPL-22 output needs a flowreel22 motion (convert a BVH with "
                         "--topology flowreel22)", path)
    order = [names.index(rename[n]) for n in SMPL22_NAMES]
    return motion.positions()[:, order] / 100.0


def resample_to(motion: Any, fps: float) -> Any:
    """The motion at `fps` (both ends kept), or itself when already there."""
    if abs(motion.fps - fps) < 1e-6:
        return motion
    return motion.resampled(fps, cover_end=True)
