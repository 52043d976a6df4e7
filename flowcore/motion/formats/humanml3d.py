"""HumanML3D joints: `.npy` float [T, 22, 3] metres, Y up, 20 fps, the first 22 SMPL joints in SMPL
order (HumanML3D `new_joints/*.npy`, MoMask `joints/*.npy`), or [1, T, 22, 3] (T2M-GPT `_pred.npy`,
MoMask's batched saves). Read: a JointClip fitted to rotations by flowcore.motion.ikfit.
Write: the motion's joints in SMPL-22 order, metres, resampled to 20 fps (the format carries no
frame rate: a reader assumes 20) unless the `fps` option says otherwise.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import numpy as np

from flowcore.motion.formats.arrays import frames_ok, read_npy
from flowcore.motion.formats.positions import joint_clip, resample_to, smpl22_joints_m
from flowcore.motion.formats.registry import Format, Guess, Member, Probe, ReadOptions, register

FPS = 20.0
WHAT = "HumanML3D joints [T, 22, 3] (or [1, T, 22, 3]) in metres"


def _shape_error(shape: tuple[int, ...]) -> str | None:
    if len(shape) == 4 and shape[0] == 1:
        shape = shape[1:]
    if len(shape) != 3 or shape[1:] != (22, 3):
        return "not [T, 22, 3]"
    return frames_ok(shape[0])


def _sniff(pr: Probe) -> Guess | None:
    if pr.npy is None or pr.npy[1][1:2] not in ("f",):
        return None
    shape = pr.npy[0]
    if _shape_error(shape) is None:
        lead = "[1, T, 22, 3] (T2M-GPT / MoMask)" if len(shape) == 4 else "[T, 22, 3]"
        return Guess(0.9, f"shape {list(shape)}: {lead} HumanML3D joints, metres, Y up, 20 fps")
    return None


def read_joints(path: Path) -> np.ndarray:
    """[T, 22, 3] float64 metres from a HumanML3D joints file (bounded, finite)."""
    arr = read_npy(path, _shape_error, WHAT)
    return arr[0] if arr.ndim == 4 else arr


def _read(path: Path, opt: ReadOptions) -> list[Member]:
    clip, meta = joint_clip(read_joints(path), path, opt, fps=FPS, cm_per_unit=100.0, skeleton="smpl22")
    return [Member(joints=clip, meta=meta)]


def _write(motion: Any, path: Path, opt: Mapping[str, Any]) -> dict:
    fps = float(opt.get("fps") or FPS)
    m = resample_to(motion, fps)
    joints = smpl22_joints_m(m, path).astype(np.float32)
    save_npy(path, joints)
    return {"fps": fps, "frames": int(joints.shape[0]), "units": "m",
            **({"resampled_from": motion.fps} if abs(motion.fps - fps) > 1e-6 else {})}


def save_npy(path: Path, arr: np.ndarray) -> None:
    """np.save through flowcore.base.atomic (temporary file, fsync, rename; the usual file mode)."""
    from flowcore.base.atomic import atomic_write

    atomic_write(path, lambda f: np.save(f, arr, allow_pickle=False))


register(Format("humanml3d", (".npy",), "HumanML3D joints .npy [T, 22, 3] (or [1, T, 22, 3]), metres, Y up, "
                "20 fps, SMPL-22 order", read=_read, write=_write, sniff=_sniff))
