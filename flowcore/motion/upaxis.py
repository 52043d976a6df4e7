"""Up axis and size checks on BVH files as they come from other tools.

flowreel works in centimetres with Y up (the character faces +Z, the floor is the XZ plane). Some
exporters write Z up instead (Blender's BVH export with its default axes: height along Z, the floor
in the XY plane, facing -Y); read as Y-up such a file is a character lying on its back. This module

* detects the up axis of a parsed BVH (`detect_up`) from the head-over-feet direction of the
  zero-rotation rest pose (Mixamo-style rigs, whose rest pose is a T-pose) and of sampled frames of
  the motion (Bandai-style rigs, whose rest pose is no T-pose because bones point along local X);
* converts Z-up data to Y-up exactly (`z_up_to_y_up`): a -90 degree rotation about X applied to
  every OFFSET, End Site, position channel and (by conjugation) rotation channel, so the rest
  skeleton is Y-up too; every world position p becomes R p = (x, z, -y): a character standing on
  z = 0 and facing -Y ends up standing on y = 0 and facing +Z;
* resolves the user's choice (`orient_bvh`, up = "auto" | "y" | "z") and warns about implausible
  character heights (`check_height`: units in metres or millimetres, or an undetected Z-up file).

Warnings are `flowcore.base.errors.InputWarning` (issued with `warnings.warn`, printed by the CLI as
"flowreel CMD: warning: FILE: ...").
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Literal

import numpy as np

from flowcore.base.errors import InputError, InputWarning

if TYPE_CHECKING:
    from flowcore.motion.bvh import BVH

Up = Literal["auto", "y", "z"]
UP_CHOICES: tuple[str, ...] = ("auto", "y", "z")
#: Z-up -> Y-up: rotation by -90 degrees about X, (x, y, z) -> (x, z, -y).
Z_TO_Y = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
#: Plausible character heights (Skeleton.height(), cm): outside, `check_height` warns.
HEIGHT_RANGE_CM = (50.0, 400.0)
#: A head-over-feet direction counts for an axis when its cosine with the axis exceeds this (37 deg).
_DECISIVE = 0.8
_FRAMES = 48  # frames sampled for the motion vote

_HEAD_RE = re.compile(r"^head$")
_FOOT_RE = re.compile(r"^(left|right|l|r)?[._ ]?(foot|ankle)([._ ]?(l|r|left|right))?$")


@dataclass(frozen=True)
class UpGuess:
    """Result of `detect_up`: `up` is "y", "z" or None (undecided); `rest` and `motion` are the
    two votes (axis or None) and `rest_dir` / `motion_dir` the unit head-over-feet directions [3]."""

    up: str | None
    rest: str | None
    motion: str | None
    rest_dir: np.ndarray | None
    motion_dir: np.ndarray | None

    def describe(self) -> str:
        parts = []
        for what, d in (("rest pose", self.rest_dir), ("motion", self.motion_dir)):
            if d is not None:
                parts.append(f"{what}: head over feet along ({d[0]:+.2f}, {d[1]:+.2f}, {d[2]:+.2f})")
        return "; ".join(parts) or "no head/foot joints found"


def _short(name: str) -> str:
    return name.rsplit(":", 1)[-1].lower()


def _landmarks(names: list[str]) -> tuple[int | None, list[int]]:
    """(head joint, foot joints) by name: `Head`, `LeftFoot` / `Foot_L` / `l_ankle` (namespaces
    such as `mixamorig:` ignored)."""
    short = [_short(n) for n in names]
    head = next((i for i, n in enumerate(short) if _HEAD_RE.match(n)), None)
    feet = [i for i, n in enumerate(short) if _FOOT_RE.match(n)]
    return head, feet


def _vote(v: np.ndarray) -> tuple[str | None, np.ndarray | None]:
    """Unit direction [3] -> "y" / "z" / None (decisive only when it is within 37 degrees of +Y/+Z)."""
    n = float(np.linalg.norm(v))
    if not np.isfinite(n) or n < 1e-6:
        return None, None
    d = v / n
    if d[1] > _DECISIVE:
        return "y", d
    if d[2] > _DECISIVE:
        return "z", d
    return None, d


def _head_over_feet(pos: np.ndarray, head: int, feet: list[int]) -> np.ndarray:
    """pos [..., J, 3] (cm) -> [..., 3] head minus the mean of the feet (or of the root joint)."""
    base = pos[..., feet, :].mean(axis=-2) if feet else pos[..., 0, :]
    return pos[..., head, :] - base


def _bvh_positions(bvh: "BVH", frames: np.ndarray | None) -> np.ndarray:
    """World positions [T, J, 3] (cm) of the full rig: the zero-rotation rest pose (frames None,
    T = 1) or the given frames of the motion."""
    from flowcore.motion.bvh import BVH
    from flowcore.motion.kinematics import fk_numpy

    parents = [int(j.parent) for j in bvh.joints]
    if frames is None:
        offsets = bvh.local_translations()[:1] if bvh.n_frames else bvh.offsets[None]
        rot = np.broadcast_to(np.eye(3), (1, len(parents), 3, 3))
        return fk_numpy(rot, np.zeros((1, 3)), offsets[0], parents)[1]
    sub = BVH(joints=bvh.joints, frame_time=bvh.frame_time, motion=bvh.motion[frames], path=bvh.path)
    trans = sub.local_translations()
    return fk_numpy(sub.local_rotations(), trans[:, 0], trans, parents)[1]


def detect_up(bvh: "BVH") -> UpGuess:
    """Guess a BVH's up axis from the head-over-feet direction of its zero-rotation rest pose and of
    up to 48 evenly spaced frames (their median direction). `up` is "z" only when some vote says Z
    and none says Y (a Y-up rig lying down in its clip keeps its Y-up rest vote; a Z-up rest rig whose
    root rotation stands it up in Y is left alone), "y" when a vote says Y, else None."""
    head, feet = _landmarks([j.name for j in bvh.joints])
    if head is None or not bvh.joints:
        return UpGuess(None, None, None, None, None)
    rest, rest_dir = _vote(_head_over_feet(_bvh_positions(bvh, None)[0], head, feet))
    motion, motion_dir = None, None
    if bvh.n_frames:
        frames = np.unique(np.linspace(0, bvh.n_frames - 1, min(_FRAMES, bvh.n_frames)).round().astype(int))
        v = _head_over_feet(_bvh_positions(bvh, frames), head, feet)  # [F, 3]
        v = v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-9)
        motion, motion_dir = _vote(np.median(v, axis=0))
    votes = {rest, motion} - {None}
    up = "y" if "y" in votes else ("z" if "z" in votes else None)
    return UpGuess(up, rest, motion, rest_dir, motion_dir)


def _signed_axes(R: np.ndarray) -> list[tuple[int, float]]:
    """For a signed permutation matrix R: axis a -> (b, s) with R e_a = s e_b."""
    out = []
    for a in range(3):
        b = int(np.argmax(np.abs(R[:, a])))
        out.append((b, float(np.sign(R[b, a]))))
    return out


def rotate_bvh(bvh: "BVH", R: np.ndarray) -> "BVH":
    """A copy of `bvh` with all its data rotated by the axis-swapping rotation R (a signed
    permutation, det +1): OFFSETs and End Sites become R o, position channels are relabelled and
    sign-flipped (R t), rotation channels about axis a become channels about R a (so each local
    rotation L becomes R L R^T). Every world position p of the result is exactly R p."""
    R = np.asarray(R, dtype=np.float64)
    if not (np.allclose(np.abs(R).sum(axis=0), 1) and np.allclose(np.abs(R), np.abs(R).round())
            and np.isclose(np.linalg.det(R), 1.0)):
        raise ValueError("R must be a rotation that permutes the axes (signed permutation, det +1)")
    axes = _signed_axes(R)
    letters = "XYZ"
    motion = bvh.motion.copy()
    joints = []
    col = 0
    for j in bvh.joints:
        channels = []
        for c in j.channels:
            b, s = axes[letters.index(c[0])]
            channels.append(letters[b] + c[1:])
            if s < 0:
                motion[:, col] = -motion[:, col]
            col += 1
        end = None if j.end_site is None else R @ j.end_site
        joints.append(replace(j, offset=R @ j.offset, channels=channels, end_site=end))
    return type(bvh)(joints=joints, frame_time=bvh.frame_time, motion=motion, path=bvh.path)


def z_up_to_y_up(bvh: "BVH") -> "BVH":
    """Z-up BVH data -> Y-up: every world position (x, y, z) -> (x, z, -y) (cm), rest skeleton included."""
    return rotate_bvh(bvh, Z_TO_Y)


def check_up(up: str, path: object = None) -> str:
    """Validate an `up` option value; InputError naming the file otherwise."""
    if up not in UP_CHOICES:
        raise InputError(f"up axis {up!r} is not one of {', '.join(UP_CHOICES)}", path)  # type: ignore[arg-type]
    return up


def orient_bvh(bvh: "BVH", up: str = "auto") -> tuple["BVH", dict]:
    """Apply the user's up-axis choice to a parsed BVH: "z" converts Z-up data to Y-up, "y" keeps the
    data (warning when it looks Z-up), "auto" detects and converts Z-up data with a warning.
    Returns (Y-up BVH, info for the motion meta: {"up": given, "converted": bool, "detected": ...})."""
    check_up(up, bvh.path)
    if up == "z":
        return z_up_to_y_up(bvh), {"up": up, "converted": True}
    guess = detect_up(bvh)
    info = {"up": up, "converted": False, "detected": guess.up}
    if guess.up != "z":
        return bvh, info
    where = bvh.path or "BVH"
    if up == "y":
        warnings.warn(f"{where}: the data looks Z-up ({guess.describe()}), but it is read as Y-up because "
                      "--up y / up: y was given: the character will lie on its back; pass --up z (or --up auto) "
                      "to stand it up", InputWarning, stacklevel=3)
        return bvh, info
    warnings.warn(f"{where}: Z-up data detected ({guess.describe()}); converted to Y-up (a -90 degree rotation "
                  "about X). Pass --up y (job files: up: y) to read it unchanged, --up z to silence this",
                  InputWarning, stacklevel=3)
    info["converted"] = True
    return z_up_to_y_up(bvh), info


def scale_bvh(bvh: "BVH", scale: float) -> "BVH":
    """A copy of `bvh` with every length (OFFSETs, End Sites, position channels) multiplied by
    `scale` (e.g. 100 for a file in metres, 0.1 for millimetres); rotations unchanged."""
    if not (np.isfinite(scale) and scale > 0):
        raise InputError(f"scale must be a positive number, got {scale!r}", bvh.path)
    if scale == 1.0:
        return bvh
    motion = bvh.motion.copy()
    joints, col = [], 0
    for j in bvh.joints:
        for c in j.channels:
            if c.endswith("position"):
                motion[:, col] *= scale
            col += 1
        end = None if j.end_site is None else j.end_site * scale
        joints.append(replace(j, offset=j.offset * scale, end_site=end))
    return type(bvh)(joints=joints, frame_time=bvh.frame_time, motion=motion, path=bvh.path)


def height_problem(height_cm: float) -> str | None:
    """Why a character height (cm) is implausible, or None when it is within HEIGHT_RANGE_CM."""
    lo, hi = HEIGHT_RANGE_CM
    if not np.isfinite(height_cm):
        return "height is not finite"
    if height_cm < lo:
        hint = ("the file is probably in metres (a person is ~1.7 m): pass --scale 100" if height_cm < 5 else
                "it may be Z-up (pass --up z) or not in centimetres (--scale F multiplies lengths by F)")
        return f"character height {height_cm:.3g} cm is below {lo:g} cm: {hint}"
    if height_cm > hi:
        hint = ("the file is probably in millimetres (a person is ~1700 mm): pass --scale 0.1" if height_cm > 1000
                else "check the file's units: flowreel expects centimetres (--scale F multiplies lengths by F)")
        return f"character height {height_cm:.4g} cm is above {hi:g} cm: {hint}"
    return None


def check_height(height_cm: float, path: object = None) -> str | None:
    """Warn (InputWarning) when a loaded character's height (Skeleton.height(), cm) is implausible;
    returns the message (None when plausible). Never raises: tiny or huge rigs may be intended."""
    msg = height_problem(height_cm)
    if msg is not None:
        msg = f"{path}: {msg}" if path is not None else msg
        warnings.warn(msg, InputWarning, stacklevel=3)
    return msg
