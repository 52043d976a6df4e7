"""Automatic rig maps: any humanoid BVH rig onto flowreel22, from its hierarchy and name hints.

Why: a rig with unfamiliar joint names (SnapMoGen's Bitmoji `C_spine0001_bind_JNT`, Unreal's
`clavicle_l`, Rigify's `upper_arm.L`, or names that say nothing) is still a humanoid tree: a hips
joint where two legs go down and a spine goes up, a chest where two arms and the neck branch. This
module finds that structure, assigns the flowreel roles along each chain, and returns an ordinary
`TopologyMap` (so pruning, the T-pose step and virtual-joint insertion are the same exact code as for
the built-in maps), together with a report: the map chosen, how each role was decided and a
confidence. `write_map_yaml` stores it as a map file the user can edit and pass with --topology-map.

Structure (on the rest pose if it is humanoid-looking, else on frame 0; Y up, lengths in file units):
* hips: the first joint from the root with an up-going child (the spine) and two down-going
  chains (the legs; one zero-length joint between, like Mixamo's `Pelvis`, is allowed);
* spine: from the hips upwards along the longest chain to the chest, the first joint with two long
  side chains (arms, reach >= 20 % of the height) besides the neck chain (the one holding a joint
  named head/neck, else the one reaching highest);
* each limb chain follows the child with the longest reach; roles along it come from name tokens
  when they give every role of the limb in order, else from the position in the chain (the hand is
  the first joint below the arm with three or more children (fingers), else the fourth);
* left/right: from name markers (L_, _l, Left, .L, lShldr ...) when both chains of a pair carry
  opposite ones, else from the pose: left = up x forward, forward = ankle -> toe.
Joints named twist/roll/split/helper/end are skipped (pruned like fingers). Missing middle joints
are inserted as virtual joints with identity rotation: Spine1 (a two-joint spine), Neck (head straight
on the chest), a clavicle (arm straight on the chest).

T-pose: when every mapped bone of the rest pose lies within TPOSE_TOLERANCE_DEG of its canonical
direction (spine up, left arm +X, legs down, feet +Z), the zero-rotation rest pose is the T-pose
(`tpose: zero`, exact, as for Mixamo). Otherwise it is constructed (`tpose: construct`, as for Bandai)
with frame 0 of the clip as the reference standing pose for the roll about each bone: an assumption
the report states (a clip that does not start standing gets twisted limbs; edit the map then).
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

from flowcore.base.errors import InputError, InputWarning
from flowcore.motion.kinematics import fk_numpy
from flowcore.motion.topology import (CANONICAL, Insert, TopologyMap, canonical_direction, load_topology,
                                      reference_pose_from_frame)

if TYPE_CHECKING:
    from flowcore.motion.bvh import BVH

#: Largest angle (degrees) between a rest-pose bone and its canonical T-pose direction for the rest
#: pose to count as the T-pose (Mixamo rest poses: under 10 degrees; a relaxed A-pose: ~45).
TPOSE_TOLERANCE_DEG = 20.0
LIMB_MIN_REACH = 0.20   # arm / leg chains reach at least this fraction of the body height
LEG_DROP = 0.30         # a leg's subtree reaches this fraction of the height below its branch joint
SPINE_RISE = 0.15       # the spine's subtree reaches this fraction above the hips
MAX_DEPTH = 256

_HELPER = {"twist", "roll", "split", "helper", "nub", "end", "tip", "jiggle", "ik", "pole", "corrective",
           "null", "dummy", "aux"}
_FINGER = {"thumb", "index", "middle", "ring", "pinky", "little", "finger", "fingers", "pinkie"}
_LEFT_TOK, _RIGHT_TOK = {"l", "left", "lf", "lft"}, {"r", "right", "rt", "rgt"}
ARM_ROLES = ("shoulder", "arm", "elbow", "wrist")
LEG_ROLES = ("hip", "knee", "ankle", "toe")


def tokens(name: str) -> list[str]:
    """Lower-case word tokens of a joint name: namespace dropped, camelCase, digits and any
    punctuation split (`C_spine0001_bind_JNT` -> c spine 0001 bind jnt, `lShldr` -> l shldr)."""
    n = name.rsplit(":", 1)[-1]
    n = re.sub(r"([a-z0-9])([A-Z])", r"\1 \2", n)
    n = re.sub(r"([A-Z]+)([A-Z][a-z])", r"\1 \2", n)
    parts = re.split(r"[^A-Za-z0-9]+|(?<=[A-Za-z])(?=\d)|(?<=\d)(?=[A-Za-z])", n)
    return [p.lower() for p in parts if p]


def name_side(name: str) -> int:
    """+1 left, -1 right, 0 unknown, from the name's side markers."""
    t = set(tokens(name))
    left, right = bool(t & _LEFT_TOK), bool(t & _RIGHT_TOK)
    return 0 if left == right else (1 if left else -1)


def is_helper(name: str) -> bool:
    return bool(set(tokens(name)) & _HELPER)


def _arm_keyword(name: str, has_clavicle: bool) -> str | None:
    t = set(tokens(name))
    s = "".join(tokens(name))
    if t & _FINGER:
        return None
    if t & {"clavicle", "clav", "collar", "collarbone"}:
        return "shoulder"
    if t & {"hand", "wrist"}:
        return "wrist"
    if any(k in s for k in ("forearm", "lowerarm", "lowarm")) or "elbow" in t:
        return "elbow"
    if any(k in s for k in ("upperarm", "uparm", "bicep")):
        return "arm"
    if t & {"shoulder", "shldr"}:
        return "arm" if has_clavicle else "shoulder"
    if "arm" in t:
        return "arm"
    return None


def _leg_keyword(name: str) -> str | None:
    t = set(tokens(name))
    s = "".join(tokens(name))
    if t & {"toe", "toes", "ball"} or "toebase" in s:
        return "toe"
    if t & {"foot", "ankle"}:
        return "ankle"
    if any(k in s for k in ("upleg", "upperleg", "thigh", "femur")) or "hip" in t:
        return "hip"
    if t & {"shin", "calf", "knee", "leg"} or any(k in s for k in ("lowerleg", "lowleg")):
        return "knee"
    return None


def _center_keyword(name: str) -> str | None:
    t = set(tokens(name))
    if "head" in t:
        return "head"
    if "neck" in t:
        return "neck"
    if t & {"spine", "chest", "torso", "back", "abdomen", "waist", "lowerback", "upperback", "spn", "belly"}:
        return "spine"
    return None


@dataclass
class AutoMap:
    """The result of `auto_map`: `tmap` (usable by apply_topology), `roles` {role: source joint or
    "(virtual)"}, `how` {role: "name" | "structure" | "virtual"}, `confidence` in [0, 1] (share of the
    mapped roles whose name agrees with the structure, sides included), `level` high/medium/low,
    `pose` ("rest" or "frame 0": where the structure was read), `notes` (assumptions made)."""

    tmap: TopologyMap
    roles: dict[str, str]
    how: dict[str, str]
    confidence: float
    level: str
    pose: str
    notes: list[str] = field(default_factory=list)

    def summary(self) -> str:
        named = sum(1 for v in self.how.values() if v == "name")
        return (f"automatic rig map ({self.level} confidence {self.confidence:.2f}: {named} of {len(self.how)} "
                f"roles by name, structure read on the {self.pose} pose, T-pose {self.tmap.tpose.get('source')})")


class NotHumanoid(Exception):
    """The hierarchy has no humanoid structure; the message says what is missing."""


# ====================================================================== structure
@dataclass
class _Tree:
    names: list[str]
    parents: list[int]
    pos: np.ndarray  # [J, 3]

    def __post_init__(self) -> None:
        J = len(self.names)
        self.children: list[list[int]] = [[] for _ in range(J)]
        for c, p in enumerate(self.parents):
            if p >= 0:
                self.children[p].append(c)
        self.height = float(np.ptp(self.pos[:, 1])) if J else 0.0
        self.reach = np.zeros(J)
        self.lo = self.pos[:, 1].copy()
        self.hi = self.pos[:, 1].copy()
        self.size = np.ones(J, dtype=int)
        for c in range(J - 1, 0, -1):  # parents come first: reverse order visits children first
            p = self.parents[c]
            self.reach[p] = max(self.reach[p], self.reach[c] + self.bone(c))
            self.lo[p], self.hi[p] = min(self.lo[p], self.lo[c]), max(self.hi[p], self.hi[c])
            self.size[p] += self.size[c]

    def bone(self, c: int) -> float:
        return float(np.linalg.norm(self.pos[c] - self.pos[self.parents[c]]))

    def kids(self, j: int) -> list[int]:
        """Children that are not twist/helper joints (their subtrees are still searched)."""
        return [c for c in self.children[j] if not is_helper(self.names[c]) or self.size[c] > 1]

    def chain(self, start: int) -> list[int]:
        """From `start` along the child with the longest reach, helper-named joints skipped."""
        out, j = [], start
        for _ in range(MAX_DEPTH):
            if not is_helper(self.names[j]):
                out.append(j)
            ks = self.children[j]
            if not ks:
                break
            j = max(ks, key=lambda c: self.reach[c] + self.bone(c))
        return out


def _legs_from(tr: _Tree, j: int, depth: int = 0) -> list[int] | None:
    """Two leg chains starting at children of j (or of one short joint below j, Mixamo's `Pelvis`):
    going down by LEG_DROP of the height, reaching LIMB_MIN_REACH, three joints or more."""
    downs = [c for c in tr.kids(j) if tr.lo[c] < tr.pos[j, 1] - LEG_DROP * tr.height]
    legs = [c for c in downs if tr.reach[c] + tr.bone(c) >= 1.5 * LIMB_MIN_REACH * tr.height and len(tr.chain(c)) >= 3]
    if len(legs) >= 2:
        return sorted(legs, key=lambda c: -tr.reach[c])[:2]
    if depth == 0:
        for c in downs:
            if tr.bone(c) < 0.1 * tr.height and (sub := _legs_from(tr, c, 1)):
                return sub
    return None


def _find_hips(tr: _Tree) -> tuple[int, list[int], int]:
    j = 0
    for _ in range(MAX_DEPTH):
        legs = _legs_from(tr, j)
        if legs:
            in_legs = {a for leg in legs for a in _ancestors_below(tr, leg, j)}
            ups = [c for c in tr.kids(j) if c not in in_legs and tr.hi[c] > tr.pos[j, 1] + SPINE_RISE * tr.height]
            if ups:
                return j, legs, max(ups, key=lambda c: tr.hi[c])
        if not tr.children[j]:
            break
        j = max(tr.children[j], key=lambda c: tr.size[c])
    raise NotHumanoid("no joint where two legs go down and a spine goes up")


def _ancestors_below(tr: _Tree, c: int, top: int) -> list[int]:
    out = []
    while c >= 0 and c != top:
        out.append(c)
        c = tr.parents[c]
    return out


def _neck_child(tr: _Tree, j: int, cands: list[int]) -> int:
    def has_head(c: int) -> bool:
        stack = [c]
        while stack:
            k = stack.pop()
            if _center_keyword(tr.names[k]) in ("head", "neck"):
                return True
            stack.extend(tr.children[k])
        return False

    named = [c for c in cands if has_head(c)]
    return (named or sorted(cands, key=lambda c: -tr.hi[c]))[0]


def _find_chest(tr: _Tree, first: int) -> tuple[list[int], list[int], int]:
    """(spine joints from the hips' up child to the chest, [arm child, arm child], neck child)."""
    spine, j = [], first
    for _ in range(MAX_DEPTH):
        if not is_helper(tr.names[j]):
            spine.append(j)
        ks = tr.kids(j)
        if len(ks) >= 3:
            neck = _neck_child(tr, j, ks)
            arms = sorted((c for c in ks if c != neck and tr.reach[c] + tr.bone(c) >= LIMB_MIN_REACH * tr.height),
                          key=lambda c: -(tr.reach[c] + tr.bone(c)))[:2]
            if len(arms) == 2 and tr.hi[neck] > tr.pos[j, 1]:
                return spine, arms, neck
        if not tr.children[j]:
            break
        j = max(tr.children[j], key=lambda c: tr.reach[c] + tr.bone(c))
    raise NotHumanoid("no chest: the spine chain from the hips never branches into two arms and a neck")


def _limb_roles(tr: _Tree, chain: list[int], roles: Sequence[str], arm: bool) -> tuple[dict[str, int], bool]:
    """{role: joint} along a limb chain, and whether names decided it. Arms may lack the clavicle
    (role absent from the result: inserted later)."""
    names = [tr.names[k] for k in chain]
    clav = arm and any(_arm_keyword(n, False) == "shoulder" and set(tokens(n)) & {"clavicle", "clav", "collar",
                                                                                  "collarbone"} for n in names)
    kw = [_arm_keyword(n, clav) if arm else _leg_keyword(n) for n in names]
    by_name: dict[str, int] = {}
    for k, r in zip(chain, kw):
        if r is not None and r not in by_name:
            by_name[r] = k
    idx = [chain.index(by_name[r]) for r in roles if r in by_name]
    if all(r in by_name for r in roles) and idx == sorted(idx) and len(set(idx)) == len(idx):
        return {r: by_name[r] for r in roles}, True
    if arm:
        h = next((i for i in range(2, len(chain)) if len(tr.kids(chain[i])) >= 3), min(3, len(chain) - 1))
        if h < 2:
            raise NotHumanoid(f"arm chain {names} is too short for upper arm, forearm and hand")
        out = {"wrist": chain[h], "elbow": chain[h - 1], "arm": chain[h - 2]}
        if h >= 3:
            out["shoulder"] = chain[h - 3]
        return out, False
    if len(chain) < 4:
        raise NotHumanoid(f"leg chain {names} has {len(chain)} joints; flowreel22 needs thigh, shin, foot and toe")
    return dict(zip(roles, chain[:4])), False


def _chain_side(tr: _Tree, chain: list[int]) -> int:
    votes = sum(name_side(tr.names[k]) for k in chain)
    return int(np.sign(votes))


@dataclass
class _Found:
    roles: dict[str, int | None]
    by_name: dict[str, bool]
    notes: list[str]


def analyse(names: Sequence[str], parents: Sequence[int], pos: np.ndarray) -> _Found:
    """Roles of a humanoid tree in one pose (Y up). Raises NotHumanoid."""
    tr = _Tree(list(names), list(parents), np.asarray(pos, dtype=np.float64))
    if tr.height <= 1e-9:
        raise NotHumanoid("the pose has no height")
    hips, legs, up = _find_hips(tr)
    spine, arms, neck = _find_chest(tr, up)
    notes: list[str] = []
    roles: dict[str, int | None] = {"pelvis": hips}
    by_name: dict[str, bool] = {"pelvis": bool(set(tokens(names[hips])) & {"hips", "hip", "pelvis", "root", "cog"})}
    chest = spine[-1]
    if len(spine) < 2:
        raise NotHumanoid(f"the spine from {names[hips]} to the chest {names[chest]} has one joint; "
                          "flowreel22 needs at least two (Spine1 is inserted for two)")
    mid = None if len(spine) == 2 else spine[(len(spine) - 1) // 2]
    for role, j in (("spine0", spine[0]), ("spine1", mid), ("spine2", chest)):
        roles[role] = j
        by_name[role] = j is not None and _center_keyword(names[j]) == "spine"
    if mid is None:
        notes.append("Spine1 inserted halfway along the two-joint spine (identity rotation)")
    nchain = tr.chain(neck)
    head = next((k for k in nchain if _center_keyword(names[k]) == "head"), None)
    if head is None:
        head = nchain[1] if len(nchain) >= 2 else nchain[0]
    before = nchain[:nchain.index(head)]
    roles["neck"], roles["head"] = (before[0] if before else None), head
    by_name["neck"] = bool(before) and _center_keyword(names[before[0]]) == "neck"
    by_name["head"] = _center_keyword(names[head]) == "head"
    if not before:
        notes.append("Neck inserted halfway between chest and head (identity rotation)")
    # limbs and sides
    leg_roles = [_limb_roles(tr, tr.chain(c), LEG_ROLES, False) for c in legs]
    arm_roles = [_limb_roles(tr, tr.chain(c), ARM_ROLES, True) for c in arms]
    fwd = np.zeros(3)
    for lr, _ in leg_roles:
        fwd += tr.pos[lr["toe"]] - tr.pos[lr["ankle"]]
    fwd[1] = 0.0
    fwd = fwd / np.linalg.norm(fwd) if np.linalg.norm(fwd) > 1e-9 else np.array([0.0, 0.0, 1.0])
    left = np.cross([0.0, 1.0, 0.0], fwd)
    for kind, pair, starts in (("leg", leg_roles, legs), ("arm", arm_roles, arms)):
        name_s = [_chain_side(tr, tr.chain(c)) for c in starts]
        geo = [float((tr.pos[max(r.values(), key=lambda k: tr.bone(k))] - tr.pos[hips]) @ left) for r, _ in pair]
        geo_s = [int(np.sign(g)) for g in geo]
        if sorted(name_s) == [-1, 1]:
            sides, from_names = name_s, True
            if geo_s != name_s and geo_s[0] != geo_s[1]:
                notes.append(f"{kind}s: names and pose disagree about left/right; names used")
        elif geo_s[0] != geo_s[1] and 0 not in geo_s:
            sides, from_names = geo_s, False
            notes.append(f"{kind}s: left/right from the pose (left = up x forward, forward = ankle -> toe)")
        else:
            raise NotHumanoid(f"cannot tell the left {kind} from the right (neither names nor pose)")
        for s, (r, named) in zip(sides, pair):
            side = "left" if s > 0 else "right"
            for role in (LEG_ROLES if kind == "leg" else ARM_ROLES):
                roles[f"{side}_{role}"] = r.get(role)
                by_name[f"{side}_{role}"] = named and from_names
                if r.get(role) is None:
                    notes.append(f"{side} clavicle inserted halfway between chest and upper arm (identity rotation)")
    _check_upright(tr, roles)
    return _Found(roles, by_name, notes)


def _check_upright(tr: _Tree, roles: dict[str, int | None]) -> None:
    up = tr.pos[roles["spine2"]] - tr.pos[roles["pelvis"]]  # type: ignore[index]
    if np.linalg.norm(up) < 1e-9 or np.degrees(np.arccos(np.clip(up[1] / np.linalg.norm(up), -1, 1))) > 50:
        raise NotHumanoid("the spine does not point up from the hips (a quadruped or a lying rig?)")
    for side in ("left", "right"):
        if tr.pos[roles[f"{side}_ankle"], 1] > tr.pos[roles[f"{side}_hip"], 1] - 0.25 * tr.height:  # type: ignore[index]
            raise NotHumanoid(f"the {side} foot is not below its hip")
        if tr.pos[roles["head"], 1] <= tr.pos[roles["spine2"], 1]:  # type: ignore[index]
            raise NotHumanoid("the head is not above the chest")


# ====================================================================== the map
def _rest_positions(bvh: "BVH") -> np.ndarray:
    from flowcore.motion.topology import source_rig

    rig = source_rig(bvh, None)
    zero = np.broadcast_to(np.eye(3), (1, len(rig.names), 3, 3))
    return fk_numpy(zero, np.zeros((1, 3)), rig.offsets, rig.parents)[1][0]


def _frame0_positions(bvh: "BVH") -> np.ndarray:
    from flowcore.motion.topology import source_rig

    rig = source_rig(bvh, None)
    return fk_numpy(rig.local_rot[:1], rig.translations[:1, 0], rig.translations[:1], rig.parents)[1][0]


def _is_tpose(pos: np.ndarray, parents: Sequence[int], roles: dict[str, int | None]) -> bool:
    """Every mapped bone (joint with a role -> the next mapped joint of its chain) within
    TPOSE_TOLERANCE_DEG of the canonical T-pose direction (left = +X, facing +Z)."""
    nxt = {"pelvis": "spine0", "spine0": "spine1", "spine1": "spine2", "spine2": "neck", "neck": "head"}
    for side in ("left", "right"):
        for a, b in zip(ARM_ROLES + LEG_ROLES, ARM_ROLES[1:] + ("",) + LEG_ROLES[1:] + ("",)):
            if b:
                nxt[f"{side}_{a}"] = f"{side}_{b}"
    for a, b in nxt.items():
        ja, jb = roles.get(a), roles.get(b)
        d = canonical_direction(a)
        if ja is None or jb is None or d is None or a == "pelvis" or a.endswith("_ankle"):  # feet keep their pitch
            continue
        v = pos[jb] - pos[ja]
        if np.linalg.norm(v) < 1e-9:
            continue
        if np.degrees(np.arccos(np.clip(v @ d / np.linalg.norm(v), -1, 1))) > TPOSE_TOLERANCE_DEG:
            return False
    return True


def auto_map(bvh: "BVH", topology: str | None = None) -> AutoMap:
    """The automatic map of a humanoid BVH rig onto flowreel22 (module docstring). Raises InputError
    naming the file and what is not humanoid."""
    topo = load_topology(topology or CANONICAL)
    if topo.name != CANONICAL:
        raise InputError(f"automatic rig maps target {CANONICAL}, not {topo.name}", getattr(bvh, "path", None))
    names = [j.name for j in bvh.joints]
    parents = [int(j.parent) for j in bvh.joints]
    rest = _rest_positions(bvh)
    try:
        found, pose = analyse(names, parents, rest), "rest"
    except NotHumanoid as exc_rest:
        if bvh.n_frames < 1:
            raise InputError(f"rig is not humanoid: {exc_rest}", getattr(bvh, "path", None)) from None
        f0 = _frame0_positions(bvh)
        try:
            found, pose = analyse(names, parents, f0), "frame 0"
        except NotHumanoid as exc:
            raise InputError(f"rig is not humanoid (rest pose: {exc_rest}; frame 0: {exc})",
                             getattr(bvh, "path", None)) from None
    rename, inserts, shown, how = {}, [], {}, {}
    for role, j in found.roles.items():
        canon = topo.roles[role]
        if j is None:
            par = topo.joint_names[topo.parents[topo.index(canon)]]
            child = next(n for k, n in enumerate(topo.joint_names) if topo.parents[k] == topo.index(canon))
            inserts.append(Insert(canon, par, child, 0.5))
            shown[role], how[role] = "(virtual)", "virtual"
        else:
            rename[names[j]] = canon
            shown[role], how[role] = names[j], "name" if found.by_name[role] else "structure"
    taken = set(rename.values())
    for n in names:  # an unmapped joint must not carry a canonical name (it would map twice)
        if n not in rename and n in taken:
            rename[n] = f"~unmapped~{n}"
    stem = Path(str(getattr(bvh, "path", None) or "rig")).name.split(".")[0]
    base = TopologyMap(name=f"auto:{stem}", topology=topo.name, rename=rename, insert=tuple(inserts),
                       tpose={"source": "zero"})
    notes = list(found.notes)
    if not _is_tpose(rest, parents, found.roles):
        if bvh.n_frames < 1:
            raise InputError("rig's rest pose is not a T-pose and the file has no frame to take a standing "
                             "reference pose from", getattr(bvh, "path", None))
        ref = reference_pose_from_frame(bvh, base, 0)
        base = TopologyMap(name=base.name, topology=base.topology, rename=rename, insert=tuple(inserts),
                           tpose={"source": "construct", "reference_order": "ZXY", "reference": ref})
        notes.append("the rest pose is not a T-pose: T-pose constructed from roles, with frame 0 taken as a natural "
                     "standing reference for the roll about each bone")
    mapped = [r for r in how if how[r] != "virtual"]
    conf = sum(how[r] == "name" for r in mapped) / max(1, len(mapped))
    level = "high" if conf >= 0.9 else "medium" if conf >= 0.5 else "low"
    return AutoMap(base, shown, how, conf, level, pose, notes)


# ====================================================================== map file
def map_yaml_text(am: AutoMap | None, names: Sequence[str], reason: str | None = None) -> str:
    """A map file (the format of flowcore/motion/topologies/mixamo.yaml) for the user to edit."""
    import yaml

    lines = ["# Rig map written by flowreel's automatic rig mapper (flowcore/motion/rigmap.py).",
             "# Edit it and pass it with --topology-map FILE (job key topology_map)."]
    if am is None:
        lines += [f"# The rig was NOT mapped: {reason}.",
                  "# Fill in `rename` {source joint: flowreel22 joint} for the 22 joints of",
                  "# flowcore/motion/topologies/flowreel22.yaml; the rig's joints are listed below.",
                  "# joints: " + ", ".join(names)]
        body = {"name": "user", "topology": CANONICAL, "rename": {}, "insert": [], "tpose": {"source": "zero"}}
    else:
        lines += [f"# {am.summary()}."] + [f"# note: {n}" for n in am.notes]
        lines += [f"# {role}: {joint} ({am.how[role]})" for role, joint in am.roles.items()]
        t = am.tmap
        body = {"name": t.name.replace("auto:", "auto-"), "topology": t.topology,
                "rename": {k: v for k, v in t.rename.items() if not v.startswith("~unmapped~")},
                "insert": [{"name": i.name, "parent": i.parent, "child": i.child, "fraction": i.fraction}
                           for i in t.insert],
                "detect": {"require": sorted(v for v in t.rename.values() if not v.startswith("~"))},
                "tpose": dict(t.tpose)}
    return "\n".join(lines) + "\n" + yaml.safe_dump(body, sort_keys=False, width=110)


def map_path_for(bvh: "BVH") -> Path | None:
    """Where the map file of a BVH goes: beside it, `<stem>.map.yaml` (None for a BVH without a path)."""
    p = getattr(bvh, "path", None)
    if not p:
        return None
    p = Path(str(p))
    return p.with_name(p.name.split(".")[0] + ".map.yaml")


def write_map_yaml(text: str, path: Path) -> tuple[str, bool]:
    """Write the map file atomically unless one exists (the user may have edited it). Returns (a
    phrase for messages, whether it was written)."""
    from flowcore.base.atomic import atomic_write_text

    if path.exists():
        return f"a map file already exists at {path} (not overwritten; pass it with --topology-map to use it)", False
    try:
        atomic_write_text(path, text)
    except OSError as exc:
        return f"could not write the map file {path} ({exc.strerror or exc})", False
    return f"wrote the map to {path} (edit it and pass it with --topology-map)", True


def resolve_auto(bvh: "BVH", topology: str | None, not_matched: str) -> TopologyMap:
    """The hook of map_choice.resolve_map for rigs no built-in map matches: the automatic map, reported
    by an InputWarning and written beside the BVH; a non-humanoid rig raises InputError (message
    starting "rig not recognised", `not_matched` says what was tried) with a started map file."""
    path = map_path_for(bvh)
    src = getattr(bvh, "path", None)
    names = [j.name for j in bvh.joints]
    try:
        am = auto_map(bvh, topology)
    except InputError as exc:
        reason = str(exc)[len(f"{src}: "):] if src and str(exc).startswith(f"{src}: ") else str(exc)
        where = "" if path is None else "; " + write_map_yaml(map_yaml_text(None, names, reason), path)[0]
        raise InputError(f"rig not recognised for topology {topology or CANONICAL}: {not_matched}, and the "
                         f"automatic map failed: {reason}{where}", src) from None
    where, wrote = ("", False) if path is None else write_map_yaml(map_yaml_text(am, names), path)
    chosen = ", ".join(f"{r}={j}" for r, j in am.roles.items())
    warnings.warn(InputWarning(f"{src or 'BVH'}: {not_matched}; {am.summary()}: {chosen}"
                               f"{'; ' + where if where else ''}"), stacklevel=3)
    if wrote:
        am.tmap = TopologyMap(**{**am.tmap.__dict__, "path": str(path)})
    return am.tmap


__all__ = ["AutoMap", "NotHumanoid", "analyse", "auto_map", "map_yaml_text", "resolve_auto", "tokens",
           "write_map_yaml"]
