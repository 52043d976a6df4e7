"""KIT-ML joints: `.npy` float [T, 21, 3] (also [1, T, 21, 3]), Y up, 12.5 fps, the 21-joint KIT chain
(HumanML3D paramUtil kit_kinematic_chain; topologies/kit21.yaml). Read only.

Units: KIT's processed joints are not in metres (the MMM data are millimetres, and rescaled copies
circulate), so the unit is detected from the body: the standing height implied by the bone lengths
(legs + spine to the head joint, x 1.15 for the head above its joint and the ankle height) is compared
with 170 cm for each candidate unit (mm, cm, m) and the closest wins; an InputWarning and
meta["assumed"] say which. `scale` (ReadOptions / --scale / job key) turns the file into millimetres
and skips the detection. Sides: a mirrored file (the nominal left chain on the right, seen from the
feet's forward direction) is swapped back, and meta["kit_sides"] says so.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from flowcore.base.errors import InputWarning
from flowcore.motion.formats.arrays import frames_ok, read_npy
from flowcore.motion.formats.positions import joint_clip
from flowcore.motion.formats.registry import Format, Guess, Member, Probe, ReadOptions, register

FPS = 12.5
WHAT = "KIT-ML joints [T, 21, 3]"
#: kit21 parents (kit_kinematic_chain [[0,11,12,13,14,15],[0,16,17,18,19,20],[0,1,2,3,4],[3,5,6,7],[3,8,9,10]]).
PARENTS = (-1, 0, 1, 2, 3, 3, 5, 6, 3, 8, 9, 0, 11, 12, 13, 14, 0, 16, 17, 18, 19)
NAMES = ("root", "BP", "BT", "BLN", "BUN", "LS", "LE", "LW", "RS", "RE", "RW",
         "LH", "LK", "LA", "LMrot", "LF", "RH", "RK", "RA", "RMrot", "RF")
LEFT_ARM, RIGHT_ARM, LEFT_LEG, RIGHT_LEG = (5, 6, 7), (8, 9, 10), (11, 12, 13, 14, 15), (16, 17, 18, 19, 20)
SPINE_TO_HEAD = (1, 2, 3, 4)
#: Candidate units, in cm per file unit.
UNITS = {"mm": 0.1, "cm": 1.0, "m": 100.0}
TYPICAL_HEIGHT_CM = 170.0
HEIGHT_FACTOR = 1.15  # standing height / (hip-to-ankle + pelvis-to-head-joint), a typical adult


def _shape_error(shape: tuple[int, ...]) -> str | None:
    if len(shape) == 4 and shape[0] == 1:
        shape = shape[1:]
    if len(shape) != 3 or shape[1:] != (21, 3):
        return "not [T, 21, 3]"
    return frames_ok(shape[0])


def _sniff(pr: Probe) -> Guess | None:
    if pr.npy is None or pr.npy[1][1:2] != "f" or _shape_error(pr.npy[0]) is not None:
        return None
    return Guess(0.9, f"shape {list(pr.npy[0])}: KIT-ML joints (21-joint chain), 12.5 fps, unit detected")


def body_height(pos: np.ndarray) -> float:
    """Standing height (file units) implied by median bone lengths of [T, 21, 3] positions."""
    par = np.array([max(p, 0) for p in PARENTS])
    length = np.median(np.linalg.norm(pos - pos[:, par], axis=-1), axis=0)
    leg = 0.5 * (length[[12, 13]].sum() + length[[17, 18]].sum())  # hip -> knee -> ankle
    return float(HEIGHT_FACTOR * (leg + length[list(SPINE_TO_HEAD)].sum()))


def detect_unit(pos: np.ndarray) -> tuple[str, float, float]:
    """(unit name, cm per unit, implied height cm) closest to a typical adult on a log scale."""
    h = body_height(pos)
    name = min(UNITS, key=lambda u: abs(np.log(max(h * UNITS[u], 1e-12) / TYPICAL_HEIGHT_CM)))
    return name, UNITS[name], h * UNITS[name]


def fix_sides(pos: np.ndarray) -> tuple[np.ndarray, str]:
    """Swap the chains of a mirrored file so that the nominal left chains are on the character's left
    (+X when it faces +Z: left = up x forward, forward = the feet's ankle -> toe direction)."""
    fwd = (pos[:, 15] - pos[:, 13]) + (pos[:, 20] - pos[:, 18])
    fwd[:, 1] = 0.0
    left = np.cross(np.array([0.0, 1.0, 0.0]), fwd)
    side = float(np.sum((pos[:, 11] - pos[:, 16]) * left))
    if side >= 0:
        return pos, "as named"
    out = pos.copy()
    for a, b in ((LEFT_ARM, RIGHT_ARM), (LEFT_LEG, RIGHT_LEG)):
        out[:, list(a)], out[:, list(b)] = pos[:, list(b)], pos[:, list(a)]
    return out, "swapped (the file's left chains were on the right)"


def kit_clip(pos: np.ndarray, path: Path, opt: ReadOptions, fps: float = FPS) -> tuple:
    """(JointClip, meta) for KIT positions in file units: unit detection, side check (module docstring)."""
    pos, sides = fix_sides(pos)
    if opt.scale is None:
        unit, cm, height = detect_unit(pos)
        warnings.warn(InputWarning(f"{path}: KIT joints read as {unit} (the bones imply a {height:.0f} cm body); "
                                   "pass --scale (file units -> mm) to choose another"), stacklevel=4)
        assumed = {"unit": unit, "unit_detected_from": "body height", "body_height_cm": round(height, 1)}
    else:
        cm, assumed = UNITS["mm"], {"unit": f"file x {opt.scale:g} = mm (given)"}
    clip, meta = joint_clip(pos, path, opt, fps=fps, cm_per_unit=cm, skeleton="kit21", names=NAMES, parents=PARENTS,
                            assumed=assumed)
    meta["kit_sides"] = sides
    return clip, meta


def _read(path: Path, opt: ReadOptions) -> list[Member]:
    arr = read_npy(path, _shape_error, WHAT)
    clip, meta = kit_clip(arr[0] if arr.ndim == 4 else arr, path, opt)
    return [Member(joints=clip, meta=meta)]


register(Format("kit", (".npy",), "KIT-ML joints .npy [T, 21, 3], Y up, 12.5 fps, unit detected from the body "
                "height (--scale to set it)", read=_read, sniff=_sniff))
