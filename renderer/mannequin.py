"""A smooth-shaded "mannequin" body built from capsules and ellipsoids, proportioned from the
skeleton: limb thickness follows each bone's length, the torso follows the shoulder and hip widths,
and the head/hands/feet are ellipsoids sized by the figure height.

Body parts are recognised from joint names (Mixamo, Bandai, SMPL-like and most BVH naming); joints
without a recognisable name get a generic capsule whose radius follows its bone length. The
elliptic cross-sections (torso, feet) are oriented with the body's left-right axis, estimated per
frame from the left and right joints.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from renderer.geometry import bone_frames, pack_instances

_FINGER = re.compile(r"thumb|index|middle|ring|pinky|finger|carpal")
# cloth/hair/prop helper joints of production rigs (Mixamo: HairA, Hat, LSleeve, LeftPantLeg, Hood...)
_ACCESSORY = re.compile(r"hair|hat|hood|sleeve|pant|backpack|string|tongue|cape|skirt|bag|weapon|prop|jaw|eye|"
                        r"facial|anim|helper|ctrl|locator|target")


def body_part(name: str) -> str:
    """Body part of the bone(s) *owned* by a joint (segments from the joint to its children)."""
    n = name.split(":")[-1].lower()
    n = re.sub(r"(^|[_.\s])[lr](?=[_.\s]|$)", " ", n).replace("left", "").replace("right", "")
    if _ACCESSORY.search(n):
        return "accessory"
    if _FINGER.search(n):
        return "finger"
    if "forearm" in n or "lowerarm" in n or "elbow" in n:
        return "forearm"
    if "upperarm" in n or n.endswith("arm") or "arm" in n.split():
        return "upper_arm"
    if "hand" in n or "wrist" in n:
        return "hand"
    if "upleg" in n or "upperleg" in n or "thigh" in n or (n.strip(" _") in ("hip", "uphip")):
        return "thigh"
    if "lowerleg" in n or "knee" in n or "shin" in n or "calf" in n or n.endswith("leg"):
        return "shin"
    if "toe" in n:
        return "toe"
    if "foot" in n or "ankle" in n:
        return "foot"
    if "shoulder" in n or "clavicle" in n or "collar" in n:
        return "clavicle"
    if "neck" in n:
        return "neck"
    if "head" in n:
        return "head"
    if "hips" in n or "pelvis" in n or "root" in n:
        return "pelvis"
    if "spine" in n or "chest" in n or "torso" in n or "back" in n:
        return "spine"
    return "generic"


@dataclass
class Segment:
    """One capsule: from joint `a` to joint `b` (b >= 0) or, for b < 0, `extend` cm beyond `a` along
    the parent->a direction, starting `lift` cm past a. Radii in cm: rx (left-right), ry, rz (caps)."""

    a: int
    b: int
    rx: float
    ry: float
    rz: float
    extend: float = 0.0
    lift: float = 0.0


def build_segments(parents: np.ndarray, names: list[str] | None, sides: np.ndarray, rest: np.ndarray,
                   height: float) -> list[Segment]:
    """Body segments for a skeleton; `rest` [J, 3] is a representative pose (bone lengths only)."""
    J = len(parents)
    h = height
    parts = [body_part(n) for n in names] if names is not None else ["generic"] * J
    children: list[list[int]] = [[] for _ in range(J)]
    for j, p in enumerate(parents):
        if p >= 0:
            children[p].append(j)
    length = np.zeros(J)
    for j, p in enumerate(parents):
        if p >= 0:
            length[j] = float(np.linalg.norm(rest[j] - rest[p]))

    def width(tag_parts: tuple[str, ...]) -> float | None:
        left = [j for j in range(J) if parts[j] in tag_parts and sides[j] == "L"]
        right = [j for j in range(J) if parts[j] in tag_parts and sides[j] == "R"]
        if left and right:
            return float(np.linalg.norm(rest[left[0]] - rest[right[0]]))
        return None

    shoulder_w = width(("upper_arm",)) or 0.22 * h
    hip_w = width(("thigh",)) or 0.11 * h
    torso_rx = float(np.clip(0.34 * shoulder_w, 0.06 * h, 0.11 * h))
    torso_ry = 0.68 * torso_rx
    segs: list[Segment] = []
    clamp = lambda v, lo, hi: float(np.clip(v, lo * h, hi * h))  # noqa: E731

    for p in range(J):
        part = parts[p]
        kids = [c for c in children[p] if length[c] > 1e-3 and parts[c] not in ("finger", "accessory")]
        if part in ("finger", "accessory"):
            continue
        if part == "head":
            segs.append(Segment(p, -1, 0.056 * h, 0.062 * h, 0.056 * h, extend=0.02 * h, lift=0.062 * h))
            continue
        if part == "hand":
            segs.append(Segment(p, -1, 0.021 * h, 0.014 * h, 0.02 * h, extend=0.045 * h, lift=0.018 * h))
            continue
        if part == "toe" and not kids:
            segs.append(Segment(p, -1, 0.024 * h, 0.014 * h, 0.016 * h, extend=0.02 * h, lift=0.0))
            continue
        for c in kids:
            L = length[c]
            if part in ("pelvis", "spine") and parts[c] == "generic":
                continue   # an unknown helper hanging off the torso would get the torso's girth
            if part == "pelvis":
                if parts[c] == "thigh":
                    r = float(np.clip(0.34 * hip_w, 0.035 * h, 0.055 * h))
                    segs.append(Segment(p, c, r, r, r))
                else:
                    segs.append(Segment(p, c, 0.9 * torso_rx, 0.95 * torso_ry, 0.9 * torso_ry))
            elif part == "spine":
                if parts[c] == "clavicle":
                    r = clamp(0.3 * L, 0.03, 0.045)
                    segs.append(Segment(p, c, r, r, r))
                elif parts[c] == "neck" or parts[c] == "head":
                    segs.append(Segment(p, c, torso_rx, torso_ry, torso_ry))
                else:
                    segs.append(Segment(p, c, torso_rx, torso_ry, torso_ry))
            elif part == "clavicle":
                r = clamp(0.35 * L, 0.03, 0.045)
                segs.append(Segment(p, c, r, r, r))
            elif part == "neck":
                r = 0.03 * h
                segs.append(Segment(p, c, r, r, r))
            elif part == "upper_arm":
                r = clamp(0.14 * L, 0.022, 0.036)
                segs.append(Segment(p, c, r, r, r))
            elif part == "forearm":
                r = clamp(0.12 * L, 0.018, 0.03)
                segs.append(Segment(p, c, r, r, r))
            elif part == "thigh":
                r = clamp(0.13 * L, 0.032, 0.058)
                segs.append(Segment(p, c, r, r, r))
            elif part == "shin":
                r = clamp(0.095 * L, 0.024, 0.042)
                segs.append(Segment(p, c, r, r, r))
            elif part in ("foot", "toe"):
                segs.append(Segment(p, c, 0.026 * h, 0.017 * h, 0.02 * h))
            else:
                r = clamp(0.12 * L, 0.01, 0.04)
                segs.append(Segment(p, c, r, r, r))
    return segs


@dataclass
class MannequinLayout:
    a: np.ndarray        # [S]
    b: np.ndarray        # [S] (-1: extension)
    radii: np.ndarray    # [S, 3]
    extend: np.ndarray   # [S]
    lift: np.ndarray     # [S]
    parents: np.ndarray  # [J]
    left: np.ndarray     # [J] bool
    right: np.ndarray    # [J] bool

    @classmethod
    def build(cls, parents: np.ndarray, names: list[str] | None, sides: np.ndarray, rest: np.ndarray,
              height: float) -> "MannequinLayout":
        segs = build_segments(parents, names, sides, rest, height)
        return cls(a=np.array([s.a for s in segs], dtype=np.int64),
                   b=np.array([s.b for s in segs], dtype=np.int64),
                   radii=np.array([[s.rx, s.ry, s.rz] for s in segs], dtype=np.float64).reshape(-1, 3),
                   extend=np.array([s.extend for s in segs]), lift=np.array([s.lift for s in segs]),
                   parents=np.asarray(parents), left=np.asarray(sides) == "L", right=np.asarray(sides) == "R")


def side_axis(pos: np.ndarray, left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Per-frame left-right body axis [F, 3] (right -> left), horizontal fallback +X."""
    F = pos.shape[0]
    if left.any() and right.any():
        v = pos[:, left].mean(axis=1) - pos[:, right].mean(axis=1)
    else:
        v = np.broadcast_to(np.array([1.0, 0.0, 0.0]), (F, 3)).copy()
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.where(n > 1e-6, v / np.maximum(n, 1e-12), np.array([1.0, 0.0, 0.0]))


def mannequin_instances(pos: np.ndarray, lay: MannequinLayout, joint_colors: np.ndarray,
                        alpha: float = 1.0) -> np.ndarray:
    """Instances [F, S, 24] for positions [F, J, 3]."""
    F = pos.shape[0]
    side = side_axis(pos, lay.left, lay.right)[:, None, :]
    a = pos[:, lay.a]
    par = lay.parents[lay.a]
    prev = np.where((par >= 0)[None, :, None], pos[:, np.maximum(par, 0)], a - np.array([0.0, 1.0, 0.0]))
    up = a - prev
    upn = up / np.maximum(np.linalg.norm(up, axis=-1, keepdims=True), 1e-9)
    ext = lay.b < 0
    b = np.where(ext[None, :, None], a + upn * (lay.lift + lay.extend)[None, :, None],
                 pos[:, np.maximum(lay.b, 0)])
    start = np.where(ext[None, :, None], a + upn * lay.lift[None, :, None], a)
    d = b - start
    L = np.linalg.norm(d, axis=-1)
    fr = bone_frames(np.where(L[..., None] > 1e-6, d, upn), side)
    col_j = np.where(ext, lay.a, np.maximum(lay.b, 0))
    rgba = np.concatenate([joint_colors[col_j], np.full((len(col_j), 1), alpha)], axis=1)
    return pack_instances(fr, np.broadcast_to(lay.radii, (F,) + lay.radii.shape), start, L,
                          np.broadcast_to(rgba, (F,) + rgba.shape))
