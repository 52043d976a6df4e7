"""flowreel's own formats in the registry: the `.npz` motion file and BVH (read and write).

The code is flowcore.motion.motion / flowcore.motion.bvh; this module only registers it."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

from flowcore.motion.formats.registry import Format, Guess, Member, Probe, ReadOptions, register

NPZ_REQUIRED = ("local_rot_quat", "offsets", "parents", "format_version")


def _sniff_npz(pr: Probe) -> Guess | None:
    if pr.zip_names is None:
        return None
    names = {n[:-4] if n.endswith(".npy") else n for n in pr.zip_names}
    if all(k in names for k in NPZ_REQUIRED):
        return Guess(1.0, "a flowreel motion file (.npz with local_rot_quat, offsets, parents)")
    return None


def _read_npz(path: Path, opt: ReadOptions) -> list[Member]:
    from flowcore.motion.formats.arrays import check_npz
    from flowcore.motion.motion import load_native_motion

    check_npz(path)  # a zip bomb is refused from its directory, before anything is inflated
    return [Member(motion=retimed(load_native_motion(path, topology=opt.topology, topology_map=opt.topology_map,
                                                     up=opt.up, scale=1.0 if opt.scale is None else float(opt.scale)),
                                  opt.fps))]


def _write_npz(motion: Any, path: Path, opt: Mapping[str, Any]) -> dict:
    motion.save(path)
    return {}


def _sniff_bvh(pr: Probe) -> Guess | None:
    head = pr.head
    if head[:2] == b"\x1f\x8b":
        import zlib

        try:
            head = zlib.decompressobj(16 + zlib.MAX_WBITS).decompress(pr.head, 64)
        except zlib.error:
            return None
    if head.lstrip(b"\xef\xbb\xbf \t\r\n")[:9].upper() == b"HIERARCHY":
        return Guess(1.0, "a BVH file (starts with HIERARCHY)")
    return None


def _read_bvh(path: Path, opt: ReadOptions) -> list[Member]:
    from flowcore.motion.motion import load_native_motion

    m = load_native_motion(path, topology=opt.topology, topology_map=opt.topology_map, up=opt.up,
                           scale=1.0 if opt.scale is None else float(opt.scale))
    return [Member(motion=retimed(m, opt.fps))]


def retimed(m: Any, fps: float | None) -> Any:
    """`fps` given: the same frames played at `fps` (the user says the file's Frame Time is wrong),
    as for the formats without a rate of their own; the file's rate goes to meta["fps_in_file"]."""
    if fps is None or abs(m.fps - float(fps)) < 1e-9:
        return m
    from flowcore.motion.motion import Motion

    return Motion(m.skeleton, m.local_rot, m.root_pos, float(fps), {**m.meta, "fps_in_file": m.fps}, m.contacts)


def _write_bvh(motion: Any, path: Path, opt: Mapping[str, Any]) -> dict:
    """BVH in cm (flowreel's unit) or metres (`units: "m"`), rotation channels in `order`."""
    import numpy as np

    from flowcore.motion.bvh import write_bvh

    units = str(opt.get("units") or "cm")
    k = {"cm": 1.0, "m": 0.01}.get(units)
    if k is None:
        from flowcore.base.errors import InputError

        raise InputError(f"BVH units must be cm or m, got {units!r}", path)
    sk = motion.skeleton
    write_bvh(path, sk.joint_names, sk.parents, np.array(sk.offsets) * k, np.asarray(motion.local_rot, np.float64),
              motion.root_pos * k, motion.fps, order=str(opt.get("order") or "ZXY"))
    return {"units": units}


register(Format("flowreel-npz", (".npz",), "flowreel motion file: rotations + skeleton, cm, Y up, any fps",
                read=_read_npz, write=_write_npz, sniff=_sniff_npz))
register(Format("bvh", (".bvh", ".bvh.gz"), "BVH: hierarchy + Euler channels, cm (or --scale), Y or Z up",
                read=_read_bvh, write=_write_bvh, sniff=_sniff_bvh))
