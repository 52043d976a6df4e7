"""HumanML3D features: `.npy` float [T, 263] (`new_joint_vecs`; also [1, T, 263]), 20 fps.

Layout (HumanML3D motion_representation / process_file): [0] root yaw velocity (rad/frame, as the
arcsin of the relative quaternion's y), [1:3] root XZ velocity in the root's facing frame (m/frame),
[3] root height (m), [4:67] 21 x 3 root-relative positions, [67:193] 21 x 6 rotations, [193:259]
22 x 3 velocities, [259:263] foot contacts. Models train on (x - mean) / std: `mean` / `std` (.npy
[263] files, ReadOptions / --mean --std / job keys) undo it; without them a file whose columns look
normalised (root height near 0, contacts not 0/1) gets a warning.

Read: joints by recover_from_ric (flowcore.motion.formats.hml_math, HumanML3D's code path) -> JointClip.
Write: the motion's SMPL-22 joints at 20 fps, placed as process_file places them (floor at 0, root XZ
at the origin, frame 0 facing +Z; HumanML3D's uniform-skeleton step is not applied: the joints keep
their own bone lengths), then HumanML3D's feature extraction; T frames in, T rows out (the last pose
is repeated once for the velocities). `mean` / `std` options normalise the output.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from flowcore.base.errors import InputError, InputWarning
from flowcore.motion.formats import hml_math
from flowcore.motion.formats.arrays import frames_ok, read_npy
from flowcore.motion.formats.humanml3d import FPS, save_npy
from flowcore.motion.formats.positions import joint_clip, resample_to, smpl22_joints_m
from flowcore.motion.formats.registry import Format, Guess, Member, Probe, ReadOptions, register

D = hml_math.N_FEATURES
WHAT = "HumanML3D features [T, 263]"


def _shape_error(shape: tuple[int, ...]) -> str | None:
    if len(shape) == 3 and shape[0] == 1:
        shape = shape[1:]
    if len(shape) != 2 or shape[1] != D:
        return "not [T, 263]"
    return frames_ok(shape[0])


def _sniff(pr: Probe) -> Guess | None:
    if pr.npy is None or pr.npy[1][1:2] != "f" or _shape_error(pr.npy[0]) is not None:
        return None
    return Guess(0.9, f"shape {list(pr.npy[0])}: HumanML3D 263-dim features (new_joint_vecs), 20 fps")


def load_stat(path: str | Path, what: str) -> np.ndarray:
    """A mean or std file: .npy [263] (or [1, 263]), finite; std strictly positive."""
    arr = read_npy(Path(path), lambda s: None if s in ((D,), (1, D)) else "not [263]", f"a {what} vector [263]")
    arr = arr.reshape(D)
    if what == "std" and np.any(arr <= 0):
        raise InputError(f"std has {int(np.sum(arr <= 0))} entries <= 0; expected positive deviations", path)
    return arr


def read_features(path: Path, opt: ReadOptions) -> np.ndarray:
    """[T, 263] unnormalised features (mean/std from `opt` applied when given)."""
    data = read_npy(path, _shape_error, WHAT)
    data = data.reshape(-1, D)
    if (opt.mean is None) != (opt.std is None):
        raise InputError("give both mean and std (the model's normalisation) or neither", path)
    if opt.mean is not None:
        data = data * load_stat(opt.std, "std") + load_stat(opt.mean, "mean")
    elif looks_normalised(data):
        warnings.warn(InputWarning(f"{path}: these features look normalised (root height mean "
                                   f"{data[:, 3].mean():.2f} m, foot contacts not 0/1): pass the model's "
                                   "--mean and --std files (job keys mean, std)"), stacklevel=4)
    return data


def looks_normalised(data: np.ndarray) -> bool:
    """Unnormalised HumanML3D features have a root height of ~0.5-1.2 m and 0/1 foot contacts."""
    contacts = data[:, 259:263]
    binary = np.all((np.abs(contacts) < 1e-6) | (np.abs(contacts - 1) < 1e-6))
    return (not binary) and abs(float(data[:, 3].mean())) < 0.3


def _read(path: Path, opt: ReadOptions) -> list[Member]:
    joints = hml_math.recover_from_ric(read_features(path, opt))
    clip, meta = joint_clip(joints, path, opt, fps=FPS, cm_per_unit=100.0, skeleton="smpl22",
                            assumed={"normalised": opt.mean is not None})
    return [Member(joints=clip, meta=meta)]


def features_of_motion(motion: Any, fps: float = FPS, path: Path | None = None) -> np.ndarray:
    """[T, 263] HumanML3D features of a flowreel22 motion (see the module docstring)."""
    joints = smpl22_joints_m(resample_to(motion, fps), path)
    if joints.shape[0] < 2:
        raise InputError("263-dim features need at least 2 frames", path)
    return hml_math.features_from_joints(hml_math.canonicalise(joints))


def _write(motion: Any, path: Path, opt: Mapping[str, Any]) -> dict:
    fps = float(opt.get("fps") or FPS)
    feats = features_of_motion(motion, fps, path)
    if opt.get("mean") is not None or opt.get("std") is not None:
        if opt.get("mean") is None or opt.get("std") is None:
            raise InputError("give both mean and std to normalise the features, or neither", path)
        feats = (feats - load_stat(opt["mean"], "mean")) / load_stat(opt["std"], "std")
    save_npy(path, feats.astype(np.float32))
    return {"fps": fps, "frames": int(feats.shape[0]), "normalised": opt.get("mean") is not None}


register(Format("humanml3d-263", (".npy",), "HumanML3D features .npy [T, 263] (new_joint_vecs), 20 fps; "
                "--mean/--std undo a model's normalisation", read=_read, write=_write, sniff=_sniff))
