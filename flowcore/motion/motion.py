"""`Motion`: a skeleton plus per-frame rotations and root trajectory, and the flowreel motion file.

The motion file (`.npz`, written atomically, read with `allow_pickle=False`) is what every later
command reads. Keys (FORMAT_VERSION 1):

| key | shape / type | meaning |
|---|---|---|
| `positions` | [T, J, 3] float32 | world joint positions, cm, Y up (FK of the rest; for viewers) |
| `joint_names` | [J] unicode | |
| `parents` | [J] int64 | parents[0] == -1 |
| `fps` | float64 scalar | frames per second |
| `local_rot_quat` | [T, J, 4] float32 | local rotations (w, x, y, z), relative to the T-pose |
| `root_pos` | [T, 3] float64 | root (pelvis) world position, cm |
| `contacts` | [T, 4] bool | L heel, L toe, R heel, R toe (all False if the skeleton lacks foot roles) |
| `offsets` | [J, 3] float64 | T-pose offsets, cm, parent frame |
| `roles` | JSON str | {role: joint name} |
| `skeleton_name` | str | |
| `meta` | JSON str | source, prompts, parameters, ... |
| `format_version` | int64 scalar | |
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from flowcore.base.errors import InputError
from flowcore.base.atomic import atomic_write
from flowcore.motion.skeleton import Skeleton

FORMAT_VERSION = 1
NPZ_KEYS = ("positions", "joint_names", "parents", "fps", "local_rot_quat", "root_pos", "contacts",
            "offsets", "roles", "meta", "format_version")
BVH_SUFFIXES = (".bvh", ".bvh.gz")


def _suffix(path: str | Path) -> str:
    name = Path(path).name.lower()
    for s in (".bvh.gz", ".bvh", ".npz"):
        if name.endswith(s):
            return s
    return Path(path).suffix.lower()


def _to_quat(m: np.ndarray) -> np.ndarray:
    import torch

    from flowcore.motion.rotations import matrix_to_quat

    return matrix_to_quat(torch.from_numpy(np.ascontiguousarray(m, dtype=np.float64))).numpy()


def _to_matrix(q: np.ndarray) -> np.ndarray:
    import torch

    from flowcore.motion.rotations import quat_to_matrix

    return quat_to_matrix(torch.from_numpy(np.ascontiguousarray(q, dtype=np.float64))).numpy()


@dataclass
class Motion:
    """A motion on a skeleton: local_rot [T, J, 3, 3] relative to the skeleton's T-pose, root_pos
    [T, 3] cm (world position of joint 0), fps, JSON-able meta, optional contacts [T, 4] bool."""

    skeleton: Skeleton
    local_rot: np.ndarray
    root_pos: np.ndarray
    fps: float
    meta: dict = field(default_factory=dict)
    contacts: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.local_rot = np.asarray(self.local_rot)
        if self.local_rot.dtype not in (np.float32, np.float64):
            self.local_rot = self.local_rot.astype(np.float64)
        self.root_pos = np.asarray(self.root_pos, dtype=np.float64)
        J = self.skeleton.num_joints
        if self.local_rot.ndim != 4 or self.local_rot.shape[1:] != (J, 3, 3):
            raise ValueError(f"local_rot must be [T, {J}, 3, 3] for skeleton {self.skeleton.name!r}, "
                             f"got {self.local_rot.shape}")
        T = self.local_rot.shape[0]
        if self.root_pos.shape != (T, 3):
            raise ValueError(f"root_pos must be [{T}, 3], got {self.root_pos.shape}")
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"fps must be a positive number, got {self.fps}")
        self.fps = float(self.fps)
        if self.contacts is not None:
            self.contacts = np.asarray(self.contacts, dtype=bool)
            if self.contacts.shape != (T, 4):
                raise ValueError(f"contacts must be [{T}, 4] bool, got {self.contacts.shape}")
        if not isinstance(self.meta, dict):
            raise ValueError("meta must be a dict")

    # ------------------------------------------------------------------ views
    @property
    def n_frames(self) -> int:
        return int(self.local_rot.shape[0])

    @property
    def duration(self) -> float:
        """Seconds."""
        return self.n_frames / self.fps

    def forward(self) -> tuple[np.ndarray, np.ndarray]:
        """(global_rot [T, J, 3, 3], positions [T, J, 3]) via flowcore.motion.kinematics, float64."""
        from flowcore.motion.kinematics import fk_numpy

        return fk_numpy(self.local_rot, self.root_pos, self.skeleton.offsets, self.skeleton.parents)

    def positions(self) -> np.ndarray:
        """[T, J, 3] world positions, cm."""
        return self.forward()[1]

    def global_rotations(self) -> np.ndarray:
        """[T, J, 3, 3] global rotations (identity everywhere = the T-pose)."""
        return self.forward()[0]

    def with_contacts(self) -> "Motion":
        """A copy whose contacts are computed by flowcore.motion.contacts.foot_contacts (all False when the
        skeleton lacks ankle/toe roles)."""
        return Motion(self.skeleton, self.local_rot, self.root_pos, self.fps, dict(self.meta),
                      compute_contacts(self))

    def resampled(self, fps: float, cover_end: bool = False) -> "Motion":
        """Resampled to `fps` (rotations by quaternion slerp, root linearly), same duration span:
        frame k of the result is at time k / fps, up to the last source frame's time.
        cover_end: where the duration is not a whole number of target frames, add one last frame at
        the source's last frame time (both ends included: a user's explicit rate, e.g. `convert
        --fps`, must not drop the end of the clip); the default keeps a uniform grid (the model's)."""
        fps = float(fps)
        if not (np.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be positive, got {fps}")
        T = self.n_frames
        if T == 0 or abs(fps - self.fps) < 1e-9:
            return Motion(self.skeleton, self.local_rot.copy(), self.root_pos.copy(), fps, dict(self.meta),
                          None if self.contacts is None else self.contacts.copy())
        t_end = (T - 1) / self.fps
        n = int(np.floor(t_end * fps + 1e-9)) + 1
        src = np.arange(n) * (self.fps / fps)  # fractional source frame per target frame
        if cover_end and src[-1] < T - 1 - 1e-9:
            src = np.append(src, T - 1.0)
        i0 = np.clip(np.floor(src).astype(int), 0, T - 1)
        i1 = np.minimum(i0 + 1, T - 1)
        w = (src - i0)[:, None]
        q = _to_quat(self.local_rot)  # [T, J, 4]
        q0, q1 = q[i0], q[i1]
        dot = np.sum(q0 * q1, axis=-1, keepdims=True)
        q1 = np.where(dot < 0, -q1, q1)
        dot = np.abs(dot)
        theta = np.arccos(np.clip(dot, -1.0, 1.0))
        sin = np.sin(theta)
        wq = w[:, None]
        small = sin < 1e-6
        a = np.where(small, 1 - wq, np.sin((1 - wq) * theta) / np.where(small, 1, sin))
        b = np.where(small, wq, np.sin(wq * theta) / np.where(small, 1, sin))
        qi = a * q0 + b * q1
        qi /= np.linalg.norm(qi, axis=-1, keepdims=True)
        root = (1 - w) * self.root_pos[i0] + w * self.root_pos[i1]
        meta = dict(self.meta)
        meta["resampled_from_fps"] = self.fps
        out = Motion(self.skeleton, _to_matrix(qi).astype(self.local_rot.dtype), root, fps, meta)
        return out.with_contacts() if self.contacts is not None else out

    def cropped(self, start_s: float = 0.0, seconds: float | None = None) -> "Motion":
        """The part from `start_s` seconds on, `seconds` long (None: to the end; a span past the end
        stops at the end). Frames: first = round(start_s * fps), count = round(seconds * fps).

        Why here: `import`, `edit`, `retarget` tasks and `flowreel edit/retarget --start/--seconds`
        all crop real clips the same way. Keeps fps and skeleton, slices contacts, and records the
        crop in `meta["crop"]`. Raises InputError naming the value and the clip's length (seconds)
        when start < 0, seconds <= 0, start is not inside the clip, or fewer than 3 frames remain."""
        where = self.meta.get("source") if isinstance(self.meta.get("source"), str) else None
        length = f"the clip is {self.duration:.3f} s long ({self.n_frames} frames at {self.fps:g} fps)"
        start_s = float(start_s)
        if not (np.isfinite(start_s) and start_s >= 0):
            raise InputError(f"start must be >= 0 seconds, got {start_s:g}; {length}", where)
        if seconds is not None and not (np.isfinite(seconds) and seconds > 0):
            raise InputError(f"seconds must be > 0, got {seconds:g}; {length}", where)
        a = int(round(start_s * self.fps))
        if a >= self.n_frames:
            raise InputError(f"start={start_s:g} s is past the end of the clip: {length}", where)
        b = self.n_frames if seconds is None else min(self.n_frames, a + int(round(float(seconds) * self.fps)))
        if b - a < 3:
            raise InputError(f"start={start_s:g} s, seconds={seconds if seconds is None else f'{seconds:g}'} leaves "
                             f"{b - a} frame(s), need at least 3; {length}", where)
        out = self.take(slice(a, b))
        out.meta["crop"] = {"start_s": start_s, "seconds": None if seconds is None else float(seconds),
                            "start_frame": a, "frames": b - a, "source_frames": self.n_frames}
        return out

    def take(self, frames: "slice | np.ndarray") -> "Motion":
        """The frames `frames` (a slice or an index array; repeats allowed), as a copy: rotations,
        root, contacts and meta; fps and skeleton kept."""
        return Motion(self.skeleton, self.local_rot[frames].copy(), self.root_pos[frames].copy(), self.fps,
                      dict(self.meta), None if self.contacts is None else self.contacts[frames].copy())

    # ------------------------------------------------------------------ files
    def save(self, path: str | Path) -> None:
        """Write the .npz motion file atomically (temp file in the same folder + os.replace)."""
        path = Path(path)
        try:
            meta_json = json.dumps(self.meta, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"motion meta is not JSON-able: {exc}") from None
        contacts = self.contacts if self.contacts is not None else compute_contacts(self)
        arrays: dict[str, Any] = {
            "positions": self.positions().astype(np.float32),
            "joint_names": np.array(self.skeleton.joint_names, dtype=np.str_),
            "parents": np.array(self.skeleton.parents, dtype=np.int64),
            "fps": np.array(self.fps, dtype=np.float64),
            "local_rot_quat": _to_quat(self.local_rot).astype(np.float32),
            "root_pos": self.root_pos.astype(np.float64),
            "contacts": np.asarray(contacts, dtype=bool),
            "offsets": np.array(self.skeleton.offsets, dtype=np.float64),
            "roles": np.array(json.dumps(dict(self.skeleton.roles))),
            "skeleton_name": np.array(self.skeleton.name),
            "meta": np.array(meta_json),
            "format_version": np.array(FORMAT_VERSION, dtype=np.int64),
        }
        atomic_write(path, lambda f: np.savez_compressed(f, **arrays))

    @classmethod
    def load(cls, path: str | Path) -> "Motion":
        """Read a .npz motion file (never unpickles). Raises InputError naming the file and key."""
        path = Path(path)
        try:
            npz = np.load(path, allow_pickle=False)
        except FileNotFoundError:
            raise InputError("motion file not found", path) from None
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
            raise InputError(f"not a readable .npz motion file ({type(exc).__name__}: {exc})", path) from None
        with npz:
            missing = [k for k in NPZ_KEYS if k not in npz.files]
            if missing:
                raise InputError(f"not a flowreel motion file: missing keys {missing} (has {sorted(npz.files)})", path)

            def get(key: str) -> np.ndarray:
                try:
                    return npz[key]
                except (ValueError, OSError, zipfile.BadZipFile, EOFError) as exc:
                    raise InputError(f"key {key!r} unreadable ({exc})", path) from None

            version = int(get("format_version"))
            if version > FORMAT_VERSION:
                raise InputError(f"format_version {version} is newer than this flowreel reads ({FORMAT_VERSION})",
                                 path)
            try:
                roles = json.loads(str(get("roles")))
                meta = json.loads(str(get("meta")))
            except json.JSONDecodeError as exc:
                raise InputError(f"key 'roles' or 'meta' is not valid JSON ({exc})", path) from None
            sk_name = str(get("skeleton_name")) if "skeleton_name" in npz.files else ""
            try:
                skel = Skeleton(tuple(str(n) for n in get("joint_names")), tuple(int(p) for p in get("parents")),
                                get("offsets"), roles, sk_name)
                q = get("local_rot_quat")
                J = skel.num_joints
                if q.ndim != 3 or q.shape[1:] != (J, 4):
                    raise ValueError(f"key 'local_rot_quat' must be [T, {J}, 4], got {q.shape}")
                if not np.all(np.isfinite(q)) or np.any(np.linalg.norm(q, axis=-1) < 1e-6):
                    raise ValueError("key 'local_rot_quat' holds non-finite or zero quaternions")
                fps = float(get("fps"))
                if not 1.0 <= fps <= 1000.0:  # flowcore.motion.bvh.FPS_RANGE
                    raise ValueError(f"key 'fps' is {fps:g}; expected 1 to 1000 frames per second")
                for key in ("root_pos", "offsets"):  # flowcore.motion.bvh.MAX_ABS_VALUE: beyond, products overflow
                    a = np.asarray(get(key), dtype=np.float64)
                    if a.size and not (np.isfinite(a).all() and np.abs(a).max() <= 1e7):
                        raise ValueError(f"key {key!r} holds non-finite values or values beyond 1e7 cm")
                motion = cls(skel, _to_matrix(q), get("root_pos"), fps, meta, get("contacts"))
            except ValueError as exc:
                raise InputError(f"inconsistent motion file: {exc}", path) from None
        return motion


def compute_contacts(motion: Motion) -> np.ndarray:
    """[T, 4] bool foot contacts of a motion (zeros when the skeleton lacks ankle/toe roles)."""
    from flowcore.motion.contacts import foot_contacts

    if not motion.skeleton.has_contact_joints():
        return np.zeros((motion.n_frames, 4), dtype=bool)
    return foot_contacts(motion.positions(), motion.skeleton, motion.fps)


def motion_from_bvh(bvh: Any, topology: str | None = None, topology_map: str | Path | None = None,
                    tpose: Any = None) -> Motion:
    """A parsed BVH -> Motion. With `topology` (e.g. "flowreel22") or `topology_map` (a map YAML), the
    rig is pruned/mapped onto the topology with the T-pose as identity (flowcore.motion.topology); without,
    the full rig is kept and its zero-rotation pose taken as the T-pose."""
    from flowcore.motion import topology as topo

    fps = float(bvh.fps)
    if abs(fps - round(fps)) < 1e-4 * fps:  # "Frame Time: 0.0333333" means 30 fps
        fps = float(round(fps))
    meta: dict[str, Any] = {"source": getattr(bvh, "path", None), "source_fps": float(bvh.fps),
                            "source_frames": int(bvh.n_frames)}
    char = None
    if bvh.path and topo.detect_rig(bvh) == "mixamo":  # mixamo/{Char}/x.bvh.gz or mixamo/tpose/{Char}.bvh.gz
        p = Path(str(bvh.path))
        char = p.name.split(".")[0] if p.parent.name == "tpose" else p.parent.name
    if topology is None and topology_map is None:
        skel, local, root, info = topo.full_rig(bvh, name=char or "")
        meta.update({"rig": info["rig"], "topology": None, "tpose": info["tpose"]})
        if info["warnings"]:
            meta["warnings"] = info["warnings"]
    else:
        from flowcore.motion.map_choice import resolve_map

        tmap = resolve_map(bvh, topology, topology_map)
        name = char if (char and tmap.name == "mixamo") else tmap.name
        skel, local, root, how = topo.apply_topology_info(bvh, tmap, tpose, name=name)
        meta.update({"rig": tmap.name, "topology": tmap.topology, "topology_map": tmap.path, "tpose": how})
    m = Motion(skel, local, root, fps, meta)
    return m.with_contacts()


def require_frames(motion: Motion, path: str | Path) -> Motion:
    """`motion` unless it has no frames (e.g. a BVH with `Frames: 0`, which only a T-pose may be):
    then an InputError naming the file, so nothing downstream meets a [0, J, 3] array."""
    if motion.n_frames < 1:
        raise InputError("the motion has no frames (Frames: 0); expected at least 1 frame of motion", path)
    return motion


def _topology_names(topology: str) -> tuple[str, ...]:
    from flowcore.motion.topology import load_topology

    return load_topology(topology).joint_names


def load_native_motion(path: str | Path, topology: str | None = None, topology_map: str | Path | None = None,
                       up: str = "auto", scale: float = 1.0) -> Motion:
    """Read a motion from `.npz` (flowreel motion file) or `.bvh` / `.bvh.gz`.

    For BVH, `topology` / `topology_map` map the rig onto a topology (see motion_from_bvh); `up` is
    the file's up axis: "auto" (detect; Z-up data is converted to Y-up with an InputWarning), "y"
    (as is) or "z" (convert: world (x, y, z) -> (x, z, -y), flowcore.motion.upaxis); `scale` multiplies
    every length (100 for a file in metres). A character height (cm) outside
    flowcore.motion.upaxis.HEIGHT_RANGE_CM gives an InputWarning naming the likely cause. For .npz (always
    Y-up, cm) the stored skeleton is returned; asking for a topology it is not on, up="z" or a scale
    raises InputError."""
    from flowcore.motion.upaxis import check_up

    suffix = _suffix(path)
    check_up(up, path)
    if os.path.exists(path) and not os.path.isfile(path):  # a FIFO would block, a device never end
        what = "a folder" if os.path.isdir(path) else "not a regular file (a FIFO or device?)"
        raise InputError(f"is {what}; expected a .npz, .bvh or .bvh.gz motion file", path)
    if suffix == ".npz" and (up == "z" or scale != 1.0):
        raise InputError("flowreel .npz motion files are always Y-up in centimetres: --up z / --scale apply "
                         "to BVH files only", path)
    if suffix == ".npz":
        m = Motion.load(path)
        if topology is not None or topology_map is not None:
            from flowcore.motion.topology import load_map, load_topology

            want = load_topology(topology if topology is not None else load_map(topology_map).topology)  # type: ignore[arg-type]
            if m.skeleton.joint_names != want.joint_names:
                raise InputError(f"motion is on joints {list(m.skeleton.joint_names)[:6]}..., not on topology "
                                 f"{want.name}; convert its source BVH with --topology {want.name}", path)
        return m
    if suffix in BVH_SUFFIXES:
        from flowcore.motion.bvh import read_bvh

        return _motion_from_bvh_file(read_bvh(path), topology, topology_map, up, scale)
    raise InputError(f"unsupported motion file type {suffix!r}; expected .npz, .bvh or .bvh.gz", path)


def _motion_from_bvh_file(bvh: Any, topology: str | None, topology_map: str | Path | None, up: str,
                          scale: float) -> Motion:
    """A BVH read from a user's file -> Motion: scale, up axis (flowcore.motion.upaxis), then
    motion_from_bvh, then the plausible-height check. The choices are recorded in meta["up_axis"]."""
    from flowcore.motion.upaxis import check_height, orient_bvh, scale_bvh

    bvh, info = orient_bvh(scale_bvh(bvh, scale), up)
    m = motion_from_bvh(bvh, topology, topology_map)
    m.meta["up_axis"] = info
    if scale != 1.0:
        m.meta["scale"] = float(scale)
    check_height(m.skeleton.height(), bvh.path)
    return m


def save_motion(motion: Motion, path: str | Path, order: str = "ZXY") -> None:
    """Write `.npz` or `.bvh` / `.bvh.gz` (by suffix; BVH on the motion's skeleton, T-pose offsets,
    rotation channels in `order`, root with 6 channels). Atomic either way."""
    suffix = _suffix(path)
    if suffix == ".npz":
        motion.save(path)
    elif suffix in BVH_SUFFIXES:
        from flowcore.motion.bvh import write_bvh

        sk = motion.skeleton
        write_bvh(path, sk.joint_names, sk.parents, np.array(sk.offsets), np.asarray(motion.local_rot, np.float64),
                  motion.root_pos, motion.fps, order=order)
    else:
        raise InputError(f"unsupported output type {suffix!r}; expected .npz, .bvh or .bvh.gz", path)
