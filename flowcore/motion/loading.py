"""Reading any motion file: the one entry point (`load_motion`) over the format registry
(flowcore.motion.formats). Above flowcore.motion.motion (the Motion type and its own .npz / BVH
paths), which the format modules build on: the registry sits between the two, so the type never
imports its readers."""

from __future__ import annotations

from pathlib import Path

from flowcore.base.errors import InputError
from flowcore.motion.formats import read_motion
from flowcore.motion.formats.load import read_options
from flowcore.motion.motion import BVH_SUFFIXES, Motion, _suffix, _topology_names, load_native_motion


def load_motion(path: str | Path, topology: str | None = None, topology_map: str | Path | None = None,
                up: str = "auto", scale: float = 1.0, format: str = "auto", fps: float | None = None,
                body_model: str | None = None, mean: str | None = None, std: str | None = None,
                member: int | str | None = None) -> Motion:
    """Read one motion from any registered format (flowcore.motion.formats: flowreel .npz, BVH,
    HumanML3D joints / 263 features .npy, KIT-ML, MDM results.npy (pick `member`), SMPL-family .npz, ...).

    `format` "auto" detects from content and shape (a shape-based guess warns). `fps` overrides a
    format's frame-rate convention, `body_model` is the SMPL model folder, `mean` / `std` undo a
    model's 263-feature normalisation. BVH files take the fast path below (load_native_motion);
    position-only formats come back with fitted rotations (flowcore.motion.ikfit), on flowreel22 for
    SMPL-22 joints. A `topology` the result is not on raises InputError."""
    if format == "auto" and _suffix(path) in BVH_SUFFIXES and fps is None:
        return load_native_motion(path, topology, topology_map, up, scale)

    check = Path(path)
    if check.exists() and not check.is_file():  # a FIFO would block, a device never end
        what = "a folder" if check.is_dir() else "not a regular file (a FIFO or device?)"
        raise InputError(f"is {what}; expected a motion file", path)
    opt = read_options(fps=fps, up=up, scale=None if scale == 1.0 else scale, body_model=body_model, mean=mean,
                       std=std, topology=topology, topology_map=None if topology_map is None else str(topology_map))
    m = read_motion(path, format, opt, member).motion
    if topology is not None and m.skeleton.joint_names != _topology_names(topology):
        raise InputError(f"motion is on joints {list(m.skeleton.joint_names)[:6]}..., not on topology {topology}; "
                         "render or convert it as it is", path)
    return m
