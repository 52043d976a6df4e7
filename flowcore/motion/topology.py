"""Topologies and topology maps: how any rig's BVH becomes a `Skeleton` + rotations on a
canonical joint set, with the T-pose as identity.

Two kinds of YAML data files live in `flowcore/motion/topologies/` (users add their own by path):

* a **topology** (`flowreel22.yaml`): ordered joints with parents and roles, plus an optional
  default skeleton (T-pose offsets, cm);
* a **map** (`mixamo.yaml`, `bandai.yaml`): how a source rig maps onto a topology:
  `strip_namespace` / `strip_prefixes` (Mixamo's `mixamorig:`, `newVegas:`), `rename`
  {source: canonical}, `insert` (virtual joints, e.g. Bandai's missing `Spine1`),
  `drop_static_root` (Bandai's `joint_Root`), `detect` (joints that identify the rig) and `tpose`
  (how the rig's T-pose is obtained: `zero`, `file`, `construct`).

`apply_topology(bvh, map)` does the conversion in three exact steps:

1. **Pruning.** Full-rig FK gives every joint's global rotation and world position. Kept joints keep
   their global rotations; local rotations are re-derived relative to the nearest kept ancestor;
   kept-joint offsets are the rest-pose (zero rotation) vectors from that ancestor. World positions
   of kept joints are then reproduced exactly whenever the removed joints between two kept ones do not
   rotate (fingers, hair and leaf joints never matter; `measure_pruning_error` reports the rest).
2. **T-pose.** With T_j the global rotations of the rig's T-pose, rotations are re-expressed as
   G'_j = G_j @ T_j^-1 and offsets as o'_c = T_parent(c) @ o_c. This preserves every world position
   exactly and makes the T-pose the identity pose. `zero`: the zero-rotation rest pose is the T-pose
   (Mixamo). `construct`: T_j is built from roles and bone directions (Bandai, whose offsets point
   along each joint's local X, so zero rotation is no T-pose): spine/neck up (+Y), arms out sideways
   (left arm +X, the character faces +Z), legs down (-Y), feet forward (+Z, keeping the natural pitch
   of a reference standing pose). The roll about each bone, which positions cannot determine, is
   taken from a stored natural standing pose (minimal swing from it), so that identity means the same
   anatomical twist as a Mixamo T-pose (palms down, knees and elbows hinging the same way).
3. **Insertion.** Virtual joints are placed on a kept bone at a fraction of its length with identity
   local rotation (Bandai's `Spine1` halfway between Spine and Chest), which reproduces the source's
   world positions exactly.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np
import yaml

from flowcore.base.errors import InputError
from flowcore.motion.skeleton import Skeleton, is_role

if TYPE_CHECKING:
    from flowcore.motion.bvh import BVH

TOPOLOGY_DIR = Path(__file__).resolve().parent / "topologies"
CANONICAL = "flowreel22"
#: Built-in maps tried, in order, by `detect_rig`.
BUILTIN_MAPS = ("bandai", "mixamo")


# ====================================================================== YAML data files
def _read_yaml(path: Path) -> Any:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise InputError(f"cannot read file: {exc.strerror or exc}", path) from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        raise InputError(f"invalid YAML: {getattr(exc, 'problem', None) or exc}", path,
                         None if mark is None else mark.line + 1) from None


def _resolve(name_or_path: str | Path, what: str) -> Path:
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.exists() or "/" in str(name_or_path):
        if not p.is_file():
            raise InputError(f"{what} file not found", p)
        return p
    builtin = TOPOLOGY_DIR / f"{name_or_path}.yaml"
    if not builtin.is_file():
        raise InputError(f"unknown {what} {str(name_or_path)!r}; built-in: "
                         f"{', '.join(sorted(q.stem for q in TOPOLOGY_DIR.glob('*.yaml') if q.stem != 'presets'))}; "
                         "or give the path of a YAML file")
    return builtin


@dataclass(frozen=True)
class Topology:
    """A canonical joint set: names in index order, parents, roles, optional default offsets."""

    name: str
    joint_names: tuple[str, ...]
    parents: tuple[int, ...]
    roles: Mapping[str, str]
    default_offsets: np.ndarray | None = None
    default_name: str = ""
    path: str | None = None

    def index(self, name: str) -> int:
        return self.joint_names.index(name)

    def skeleton(self, offsets: np.ndarray, name: str = "") -> Skeleton:
        return Skeleton(self.joint_names, self.parents, offsets, dict(self.roles), name)


@dataclass(frozen=True)
class Insert:
    """A virtual joint `name` on the bone parent -> child, at `fraction` of its length."""

    name: str
    parent: str
    child: str
    fraction: float = 0.5


@dataclass(frozen=True)
class TopologyMap:
    """How a source rig maps onto a topology (see the module docstring for the keys)."""

    name: str
    topology: str
    strip_namespace: bool = False
    strip_prefixes: tuple[str, ...] = ()
    rename: Mapping[str, str] = field(default_factory=dict)
    insert: tuple[Insert, ...] = ()
    drop_static_root: str | None = None
    detect_require: tuple[str, ...] = ()
    tpose: Mapping[str, Any] = field(default_factory=lambda: {"source": "zero"})
    path: str | None = None

    def canonical_name(self, source_name: str) -> str:
        """Source joint name -> name after prefix stripping and renaming."""
        name = strip_name(source_name, self.strip_namespace, self.strip_prefixes)
        return self.rename.get(name, name)


def strip_name(name: str, strip_namespace: bool, prefixes: Sequence[str]) -> str:
    if strip_namespace and ":" in name:
        name = name.rsplit(":", 1)[1]
    for pre in prefixes:
        if name.startswith(pre) and len(name) > len(pre):
            return name[len(pre):]
    return name


@lru_cache(maxsize=32)
def _load_topology_cached(path: str) -> Topology:
    p = Path(path)
    data = _read_yaml(p)
    if not isinstance(data, dict) or not isinstance(data.get("joints"), list):
        raise InputError("expected a topology: a mapping with `name` and a list `joints` of "
                         "{name, parent, role}", p)
    names: list[str] = []
    parents: list[int] = []
    roles: dict[str, str] = {}
    for k, item in enumerate(data["joints"]):
        if not isinstance(item, dict) or "name" not in item:
            raise InputError(f"joints[{k}]: expected a mapping with `name`, `parent`, optional `role`", p)
        name, parent, role = str(item["name"]), item.get("parent"), item.get("role")
        if name in names:
            raise InputError(f"joints[{k}]: duplicate joint {name!r}", p)
        if parent is None:
            if k != 0:
                raise InputError(f"joints[{k}] ({name}): only the first joint may have no parent", p)
            parents.append(-1)
        else:
            if str(parent) not in names:
                raise InputError(f"joints[{k}] ({name}): parent {parent!r} must be listed before it", p)
            parents.append(names.index(str(parent)))
        if role is not None:
            if not is_role(str(role)):
                raise InputError(f"joints[{k}] ({name}): unknown role {role!r}", p)
            roles[str(role)] = name
        names.append(name)
    default = data.get("default_skeleton")
    offsets = None
    default_name = ""
    if default is not None:
        try:
            table = default["offsets"]
            offsets = np.array([table[n] for n in names], dtype=np.float64)
            if offsets.shape != (len(names), 3):
                raise ValueError
        except (KeyError, TypeError, ValueError):
            raise InputError("default_skeleton.offsets: expected {joint: [x, y, z]} for every joint", p) from None
        default_name = str(default.get("name", ""))
    return Topology(str(data.get("name", p.stem)), tuple(names), tuple(parents), roles, offsets, default_name, str(p))


def load_topology(name_or_path: str | Path = CANONICAL) -> Topology:
    """A topology by built-in name (`flowreel22`) or YAML path."""
    return _load_topology_cached(str(_resolve(name_or_path, "topology").resolve()))


@lru_cache(maxsize=32)
def _load_map_cached(path: str) -> TopologyMap:
    p = Path(path)
    data = _read_yaml(p)
    if not isinstance(data, dict) or "topology" not in data:
        raise InputError("expected a topology map: a mapping with `topology`, optional `strip_namespace`, "
                         "`strip_prefixes`, `rename`, `insert`, `drop_static_root`, `detect`, `tpose`", p)
    known = {"name", "topology", "strip_namespace", "strip_prefixes", "rename", "insert",
             "drop_static_root", "detect", "tpose"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise InputError(f"unknown keys {unknown}; expected {sorted(known)}", p)
    rename = data.get("rename") or {}
    if not isinstance(rename, dict):
        raise InputError("rename: expected a mapping {source name: canonical name}", p)
    inserts = []
    for k, item in enumerate(data.get("insert") or []):
        try:
            inserts.append(Insert(str(item["name"]), str(item["parent"]), str(item["child"]),
                                  float(item.get("fraction", 0.5))))
        except (KeyError, TypeError, ValueError):
            raise InputError(f"insert[{k}]: expected {{name, parent, child, fraction}}", p) from None
        if not 0.0 < inserts[-1].fraction < 1.0:
            raise InputError(f"insert[{k}]: fraction must be in (0, 1)", p)
    tpose = data.get("tpose") or {"source": "zero"}
    if not isinstance(tpose, dict) or tpose.get("source") not in ("zero", "file", "construct"):
        raise InputError("tpose.source: expected one of zero, file, construct", p)
    detect = data.get("detect") or {}
    tmap = TopologyMap(
        name=str(data.get("name", p.stem)),
        topology=str(data["topology"]),
        strip_namespace=bool(data.get("strip_namespace", False)),
        strip_prefixes=tuple(str(s) for s in (data.get("strip_prefixes") or ())),
        rename={str(a): str(b) for a, b in rename.items()},
        insert=tuple(inserts),
        drop_static_root=None if data.get("drop_static_root") is None else str(data["drop_static_root"]),
        detect_require=tuple(str(s) for s in (detect.get("require") or ())),
        tpose=dict(tpose),
        path=str(p),
    )
    topo = load_topology(tmap.topology)
    for ins in tmap.insert:
        if ins.name not in topo.joint_names or ins.parent not in topo.joint_names or ins.child not in topo.joint_names:
            raise InputError(f"insert {ins.name}: name, parent and child must be joints of topology {topo.name}", p)
        if topo.parents[topo.index(ins.name)] != topo.index(ins.parent) or \
                topo.parents[topo.index(ins.child)] != topo.index(ins.name):
            raise InputError(f"insert {ins.name}: topology {topo.name} must have {ins.parent} -> {ins.name} -> "
                             f"{ins.child}", p)
    bad = sorted(v for v in tmap.rename.values() if v not in topo.joint_names)
    if bad:
        raise InputError(f"rename: targets {bad} are not joints of topology {topo.name}", p)
    return tmap


def load_map(name_or_path: str | Path) -> TopologyMap:
    """A topology map by built-in name (`bandai`, `mixamo`) or YAML path."""
    return _load_map_cached(str(_resolve(name_or_path, "topology map").resolve()))


def default_skeleton(topology: str | Path = CANONICAL) -> Skeleton:
    """The topology's default skeleton (flowreel22: the mean Bandai-Namco T-pose, cm), stored in the
    YAML so that no data is needed at run time."""
    topo = load_topology(topology)
    if topo.default_offsets is None:
        raise InputError(f"topology {topo.name} has no default_skeleton", topo.path)
    return topo.skeleton(topo.default_offsets, topo.default_name or f"{topo.name}_default")


# ====================================================================== rig detection
def _bvh_names(bvh_or_names: "BVH | Sequence[str]") -> list[str]:
    joints = getattr(bvh_or_names, "joints", None)
    if joints is not None:
        return [j.name for j in joints]
    return list(bvh_or_names)  # type: ignore[arg-type]


def map_matches(tmap: TopologyMap, bvh_or_names: "BVH | Sequence[str]") -> bool:
    """True when every joint of the map's `detect.require` (canonical names) is in the rig."""
    names = {tmap.canonical_name(n) for n in _bvh_names(bvh_or_names)}
    required = tmap.detect_require or tuple(
        n for n in load_topology(tmap.topology).joint_names if n not in {i.name for i in tmap.insert})
    return all(r in names for r in required)


def detect_rig(bvh_or_names: "BVH | Sequence[str]", topology: str | None = None) -> str | None:
    """Name of the first built-in map (bandai, mixamo) that matches the rig (and, when given, targets
    `topology`), else None."""
    for name in BUILTIN_MAPS:
        tmap = load_map(name)
        if topology is not None and tmap.topology != load_topology(topology).name:
            continue
        if map_matches(tmap, bvh_or_names):
            return name
    return None


# ====================================================================== numeric helpers
from flowcore.motion.kinematics import fk_numpy, global_to_local_numpy  # noqa: E402


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    import torch

    from flowcore.motion.rotations import rotation_between

    return rotation_between(torch.as_tensor(a, dtype=torch.float64), torch.as_tensor(b, dtype=torch.float64)).numpy()


def _euler(angles_deg: np.ndarray, order: str) -> np.ndarray:
    import torch

    from flowcore.motion.rotations import euler_to_matrix

    return euler_to_matrix(torch.as_tensor(np.radians(angles_deg), dtype=torch.float64), order).numpy()


def _matrix_to_euler_deg(m: np.ndarray, order: str) -> np.ndarray:
    import torch

    from flowcore.motion.rotations import matrix_to_euler

    return np.degrees(matrix_to_euler(torch.as_tensor(m, dtype=torch.float64), order).numpy())


def _yaw(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def facing_yaw(positions: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    """[..., J, 3] -> [...] yaw angle (radians, about +Y) of the facing direction, measured from +Z:
    facing = (left - right across shoulders + hips) x up."""
    across = np.zeros(positions.shape[:-2] + (3,))
    for a, b in (("left_arm", "right_arm"), ("left_hip", "right_hip"),
                 ("left_shoulder", "right_shoulder")):
        if skeleton.has(a) and skeleton.has(b):
            across = across + positions[..., skeleton.index(a), :] - positions[..., skeleton.index(b), :]
    fwd = np.cross(across, np.array([0.0, 1.0, 0.0]))
    return np.arctan2(fwd[..., 0], fwd[..., 2])


# ====================================================================== source rig
@dataclass
class SourceRig:
    """A BVH's full rig after name stripping: names, parents, rest offsets [J, 3] (header), local
    rotations [T, J, 3, 3], per-frame local translations [T, J, 3] (position channels or offsets)."""

    names: list[str]
    source_names: list[str]
    parents: list[int]
    offsets: np.ndarray
    local_rot: np.ndarray
    translations: np.ndarray

    def fk(self) -> tuple[np.ndarray, np.ndarray]:
        """Full-rig FK: (global_rot [T, J, 3, 3], positions [T, J, 3]) in cm."""
        return fk_numpy(self.local_rot, self.translations[:, 0], self.translations, self.parents)


def source_rig(bvh: "BVH", tmap: TopologyMap | None = None) -> SourceRig:
    src_names = [j.name for j in bvh.joints]
    names = [tmap.canonical_name(n) for n in src_names] if tmap is not None else list(src_names)
    trans = np.asarray(bvh.local_translations(), dtype=np.float64)
    # rest offsets: the OFFSET line, or the mean of the position channels where a joint has them
    # (Bandai's non-root position channels repeat the offsets to ~1e-5 cm)
    offsets = np.array([j.offset for j in bvh.joints], dtype=np.float64).reshape(-1, 3)
    for k, j in enumerate(bvh.joints):
        if k > 0 and any(c.endswith("position") for c in j.channels) and trans.shape[0]:
            offsets[k] = trans[:, k].mean(axis=0)
    return SourceRig(names, src_names, [int(j.parent) for j in bvh.joints], offsets,
                     np.asarray(bvh.local_rotations(), dtype=np.float64), trans)


# ====================================================================== pruning
@dataclass
class Pruned:
    """Result of pruning before the T-pose step (zero-rotation rest offsets)."""

    names: list[str]
    parents: list[int]
    offsets: np.ndarray          # [K, 3] rest-pose offsets from the nearest kept ancestor
    global_rot: np.ndarray       # [T, K, 3, 3] kept joints' global rotations
    positions: np.ndarray        # [T, K, 3] kept joints' full-rig world positions (ground truth)
    source_index: list[int]      # kept joint k <- source joint source_index[k]


def _reduced_topology(topo: Topology, tmap: TopologyMap) -> tuple[list[str], list[int]]:
    """Topology without the map's inserted joints (children re-parented to the insert's parent)."""
    inserted = {i.name for i in tmap.insert}
    names = [n for n in topo.joint_names if n not in inserted]
    parents = []
    for n in names:
        p = topo.parents[topo.index(n)]
        while p >= 0 and topo.joint_names[p] in inserted:
            p = topo.parents[p]
        parents.append(-1 if p < 0 else names.index(topo.joint_names[p]))
    return names, parents


def keep_joints(rig: SourceRig, names: list[str], parents: list[int], src: list[int],
                path: str | None = None) -> Pruned:
    """The core of pruning: keep source joints `src` (named `names`, kept parents `parents`) with their
    full-rig global rotations; rest offsets = zero-rotation rest-pose vectors from the kept parent."""
    for k, s in enumerate(src):
        if parents[k] < 0:
            continue
        a, target = rig.parents[s], src[parents[k]]
        while a >= 0 and a != target:
            a = rig.parents[a]
        if a != target:
            raise InputError(f"in the rig, {rig.source_names[target]} is not an ancestor of {rig.source_names[s]}, "
                             f"but the topology makes {names[parents[k]]} the parent of {names[k]}", path)
    zero = np.broadcast_to(np.eye(3), (1, len(rig.names), 3, 3))
    _, rest = fk_numpy(zero, np.zeros((1, 3)), rig.offsets, rig.parents)
    rest = rest[0]
    offsets = np.zeros((len(names), 3))
    for k, s in enumerate(src):
        if parents[k] >= 0:
            offsets[k] = rest[s] - rest[src[parents[k]]]
    g, p = rig.fk()
    return Pruned(list(names), list(parents), offsets, g[:, src], p[:, src], list(src))


def prune(bvh: "BVH", tmap: TopologyMap, rig: SourceRig | None = None) -> Pruned:
    """Keep the topology's joints (minus inserts): global rotations kept, rest offsets measured from
    the nearest kept ancestor in the zero-rotation rest pose."""
    topo = load_topology(tmap.topology)
    rig = rig or source_rig(bvh, tmap)
    path = getattr(bvh, "path", None)
    names, parents = _reduced_topology(topo, tmap)
    where: dict[str, int] = {}
    for s, n in enumerate(rig.names):
        if n in names:
            if n in where:
                raise InputError(f"two joints map onto {n}: {rig.source_names[where[n]]} and {rig.source_names[s]} "
                                 f"(map {tmap.path})", path)
            where[n] = s
    missing = [n for n in names if n not in where]
    if missing:
        raise InputError(f"rig lacks joints {missing} needed by topology {topo.name} through map {tmap.name} "
                         f"({tmap.path}); its joints are {', '.join(rig.source_names)}", path)
    return keep_joints(rig, names, parents, [where[n] for n in names], path)


# ====================================================================== T-pose
# canonical bone directions (joint -> its primary child) by role; the character faces +Z, left is +X
_UP, _DOWN, _FWD = np.array([0.0, 1.0, 0.0]), np.array([0.0, -1.0, 0.0]), np.array([0.0, 0.0, 1.0])
_LEFT = np.array([1.0, 0.0, 0.0])


def canonical_direction(role: str) -> np.ndarray | None:
    """Direction of the bone from a joint with `role` to its primary child in the canonical T-pose
    (None for leaves: head, wrists, toes)."""
    if role == "pelvis" or role == "neck" or re.match(r"^spine\d+$", role):
        return _UP
    side, _, part = role.partition("_")
    sign = 1.0 if side == "left" else -1.0
    if part in ("shoulder", "arm", "elbow"):
        return sign * _LEFT
    if part in ("hip", "knee"):
        return _DOWN
    if part == "ankle":
        return _FWD
    return None


def _primary_child(names: list[str], parents: list[int], roles: Mapping[str, str], j: int) -> int | None:
    children = [c for c, p in enumerate(parents) if p == j]
    if not children:
        return None
    if len(children) == 1:
        return children[0]
    role_of = {v: k for k, v in roles.items()}
    # multi-child joints: the pelvis and the top of the spine carry the spine / the neck
    for c in children:
        r = role_of.get(names[c], "")
        if re.match(r"^spine\d+$", r) or r == "neck":
            return c
    return children[0]


def _lateral_pair(names: list[str], parents: list[int], roles: Mapping[str, str], j: int
                  ) -> tuple[int, int] | None:
    """(left child, right child) of a multi-child joint, by roles."""
    role_of = {v: k for k, v in roles.items()}
    children = {role_of.get(names[c], ""): c for c, p in enumerate(parents) if p == j}
    for part in ("hip", "shoulder"):
        if f"left_{part}" in children and f"right_{part}" in children:
            return children[f"left_{part}"], children[f"right_{part}"]
    return None


def construct_tpose(names: list[str], parents: list[int], offsets: np.ndarray, roles: Mapping[str, str],
                    reference_global: np.ndarray | None = None) -> np.ndarray:
    """Global rotations T [K, 3, 3] of a canonical T-pose for a rig with rest offsets [K, 3].

    For each joint with a primary child c: T_j = rotation_between(R_j o_c, d_j) @ R_j, the minimal
    swing of the reference orientation R_j (a natural standing pose facing +Z; identity when none
    is given) that points the bone along the canonical direction d_j of the joint's role. The pelvis
    and the top of the spine are then twisted about d_j so that their left/right children (hips,
    clavicles) lie symmetrically along +-X. Leaves (head, hands, toes) keep their reference rotation
    relative to the parent: T_j = T_p R_p^-1 R_j. Feet keep the reference pitch (ankle -> toe points
    forward and down as in a standing pose, not into the floor's plane) but lose any sideways yaw.
    """
    K = len(names)
    R = np.broadcast_to(np.eye(3), (K, 3, 3)).copy() if reference_global is None else np.array(reference_global)
    role_of = {v: k for k, v in roles.items()}
    T = np.zeros((K, 3, 3))
    for j in range(K):
        role = role_of.get(names[j], "")
        c = _primary_child(names, parents, roles, j)
        d = canonical_direction(role) if role else None
        if c is None or d is None or np.linalg.norm(offsets[c]) < 1e-9:
            p = parents[j]
            T[j] = R[j] if p < 0 else T[p] @ R[p].T @ R[j]
            continue
        cur = R[j] @ offsets[c]
        if role.endswith("_ankle"):
            pitch_dir = np.array([0.0, cur[1], cur[2]])
            if pitch_dir[2] > 1e-6:
                d = pitch_dir / np.linalg.norm(pitch_dir)
        Tj = _rotation_between(cur, d) @ R[j]
        pair = _lateral_pair(names, parents, roles, j)
        if pair is not None:
            lat = Tj @ (offsets[pair[0]] - offsets[pair[1]])
            lat = lat - d * (lat @ d)
            want = _LEFT - d * (_LEFT @ d)
            if np.linalg.norm(lat) > 1e-9 and np.linalg.norm(want) > 1e-9:
                Tj = _rotation_between(lat, want) @ Tj
        T[j] = Tj
    return T


def reference_globals(tmap: TopologyMap, names: list[str], parents: list[int], offsets: np.ndarray,
                      roles: Mapping[str, str]) -> np.ndarray | None:
    """Global rotations [K, 3, 3] of the map's stored reference standing pose (facing +Z), or None."""
    ref = tmap.tpose.get("reference")
    if not ref:
        return None
    order = str(tmap.tpose.get("reference_order", "ZXY"))
    local = np.broadcast_to(np.eye(3), (len(names), 3, 3)).copy()
    for k, n in enumerate(names):
        if n in ref:
            local[k] = _euler(np.asarray(ref[n], dtype=np.float64), order)
    g, p = fk_numpy(local[None], np.zeros((1, 3)), offsets, parents)
    skel = Skeleton(tuple(names), tuple(parents), offsets, dict(roles))
    yaw = facing_yaw(p[0], skel)
    return _yaw(-float(yaw))[None] @ g[0]


def reference_pose_from_frame(bvh: "BVH", tmap: TopologyMap, frame: int = 0) -> dict[str, list[float]]:
    """Local rotations (degrees, the map's reference_order) of one frame of `bvh` on the map's
    reduced topology, root yaw removed: what `tpose.reference` in a map file stores."""
    pr = prune(bvh, tmap)
    order = str(tmap.tpose.get("reference_order", "ZXY"))
    g = pr.global_rot[frame]
    topo = load_topology(tmap.topology)
    skel = Skeleton(tuple(pr.names), tuple(pr.parents), pr.offsets,
                    {r: n for r, n in topo.roles.items() if n in pr.names})
    yaw = facing_yaw(pr.positions[frame], skel)
    g = _yaw(-float(yaw))[None] @ g
    local = global_to_local_numpy(g, pr.parents)
    eul = _matrix_to_euler_deg(local, order)
    return {n: [round(float(v), 3) for v in eul[k]] for k, n in enumerate(pr.names)}


def tpose_globals(bvh: "BVH", tmap: TopologyMap, pruned: Pruned,
                  tpose: "BVH | str | Path | None" = None) -> tuple[np.ndarray, str]:
    """T-pose global rotations [K, 3, 3] of the pruned joints and a short description of their origin.

    `tpose`: a rest-pose BVH (or its path) of the same rig whose frame `tpose.frame` (default 0) is
    the T-pose; "zero" for the zero-rotation rest pose; None to follow the map's `tpose.source`."""
    topo = load_topology(tmap.topology)
    roles = {r: n for r, n in topo.roles.items() if n in pruned.names}
    K = len(pruned.names)
    source = tmap.tpose.get("source", "zero") if tpose is None else ("zero" if tpose == "zero" else "file")
    if source == "zero":
        return np.broadcast_to(np.eye(3), (K, 3, 3)).copy(), "zero-rotation rest pose"
    if source == "construct":
        ref = reference_globals(tmap, pruned.names, pruned.parents, pruned.offsets, roles)
        T = construct_tpose(pruned.names, pruned.parents, pruned.offsets, roles, ref)
        return T, "constructed from roles" + (" and the stored reference pose" if ref is not None else "")
    # source == "file"
    frame = int(tmap.tpose.get("frame", 0))
    if tpose is None:
        raise InputError(f"map {tmap.name} takes its T-pose from a rest file; pass it explicitly", tmap.path)
    from flowcore.motion.bvh import BVH, read_bvh

    tb = tpose if isinstance(tpose, BVH) else read_bvh(tpose)
    tp = prune(tb, tmap)
    if tp.names != pruned.names:
        raise InputError("T-pose file has a different rig", getattr(tb, "path", None))
    if not 0 <= frame < tp.global_rot.shape[0]:
        raise InputError(f"T-pose frame {frame} out of range", getattr(tb, "path", None))
    return tp.global_rot[frame], f"frame {frame} of {getattr(tb, 'path', 'a rest file')}"


# ====================================================================== the whole conversion
def reexpress(global_rot: np.ndarray, offsets: np.ndarray, parents: Sequence[int], T: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """Make the T-pose with global rotations T [K, 3, 3] the identity pose: G' = G T^-1 and
    o'_c = T_parent(c) o_c. World positions are unchanged: G'_p o'_c = G_p T_p^-1 T_p o_c = G_p o_c.
    Returns (G' [.., K, 3, 3], offsets' [K, 3])."""
    G = global_rot @ np.swapaxes(T, -1, -2)
    new = np.zeros_like(offsets)
    for k, p in enumerate(parents):
        if p >= 0:
            new[k] = T[p] @ offsets[k]
    return G, new


def apply_topology(bvh: "BVH", tmap: TopologyMap | str | Path, tpose: "BVH | str | Path | None" = None,
                   name: str = "") -> tuple[Skeleton, np.ndarray, np.ndarray]:
    """Map a BVH onto the map's topology: prune, re-express relative to the T-pose, insert virtual
    joints (module docstring). Returns (Skeleton with T-pose offsets, local_rot [T, J, 3, 3] float64
    relative to the T-pose, root_pos [T, 3] cm). `tpose`: see `tpose_globals`."""
    skel, local, root, _ = apply_topology_info(bvh, tmap, tpose, name)
    return skel, local, root


def apply_topology_info(bvh: "BVH", tmap: TopologyMap | str | Path, tpose: "BVH | str | Path | None" = None,
                        name: str = "") -> tuple[Skeleton, np.ndarray, np.ndarray, str]:
    """`apply_topology` plus a description of where the T-pose came from (for motion meta)."""
    if not isinstance(tmap, TopologyMap):
        tmap = load_map(tmap)
    topo = load_topology(tmap.topology)
    pr = prune(bvh, tmap)
    T, how = tpose_globals(bvh, tmap, pr, tpose)
    G, offsets = reexpress(pr.global_rot, pr.offsets, pr.parents, T)
    # insert virtual joints (identity local rotation => same global rotation as their parent)
    names = list(topo.joint_names)
    full_off = np.zeros((len(names), 3))
    full_G = np.zeros((G.shape[0], len(names), 3, 3))
    for k, n in enumerate(pr.names):
        full_off[names.index(n)] = offsets[k]
        full_G[:, names.index(n)] = G[:, k]
    for ins in tmap.insert:
        i, c = names.index(ins.name), names.index(ins.child)
        par = topo.parents[i]
        bone = full_off[c].copy()  # reduced skeleton's child offset, in the parent's frame
        full_off[i] = ins.fraction * bone
        for cc, pp in enumerate(topo.parents):
            if pp == i:
                full_off[cc] = full_off[cc] - full_off[i]
        full_G[:, i] = full_G[:, par]
    local = global_to_local_numpy(full_G, topo.parents)
    root = pr.positions[:, 0].copy()
    full_off[0] = 0.0
    skel = Skeleton(topo.joint_names, topo.parents, full_off, dict(topo.roles), name or tmap.name)
    return skel, local, root, how


def full_rig(bvh: "BVH", name: str = "") -> tuple[Skeleton, np.ndarray, np.ndarray, dict[str, Any]]:
    """Keep every joint of the BVH (no topology, original names).

    T-pose: when a built-in map recognises the rig and maps every kept joint (Bandai: all 21 joints
    under Hips), the map's T-pose is used, so the result is the Bandai skeleton in the same T-pose
    as its flowreel22 version, only without the virtual Spine1; otherwise the zero-rotation pose is
    taken as the T-pose (Mixamo: exact; unknown rigs: an assumption).

    Static root joints with a single child (Bandai's `joint_Root`: constant transform, no bone) are
    dropped, their child becoming the root with its world position and rotation, because a skeleton
    with fixed offsets could not carry the child's animated translation otherwise. Roles are filled
    in when a built-in map recognises the rig. Returns (Skeleton, local_rot, root_pos, info) with info
    = {"rig", "tpose", "warnings"}: warnings name non-root joints whose translation channels animate
    (they get their mean offset)."""
    detected = detect_rig(bvh)
    tmap = load_map(detected) if detected else None
    rig = source_rig(bvh, None)
    J = len(rig.names)
    children = [[c for c in range(J) if rig.parents[c] == j] for j in range(J)]
    root, dropped = 0, []
    while len(children[root]) == 1 and rig.translations.shape[0] and \
            np.ptp(rig.translations[:, root], axis=0).max() < 1e-6 and \
            np.ptp(rig.local_rot[:, root].reshape(-1, 9), axis=0).max() < 1e-9:
        dropped.append(root)
        root = children[root][0]
    src = [j for j in range(J) if j not in dropped]
    parents = [-1] + [src.index(rig.parents[s]) for s in src[1:]]
    pr = keep_joints(rig, [rig.names[s] for s in src], parents, src, getattr(bvh, "path", None))
    warnings = []
    if len(dropped) > 1 or (dropped and len(src) == 1):  # Bandai's one joint_Root is expected
        warnings.append(f"{len(dropped)} motionless joints with one child each ({rig.names[dropped[0]]} ... "
                        f"{rig.names[dropped[-1]]}) were dropped from the root of the chain; {len(src)} of {J} "
                        "joint(s) remain")
    for s in src[1:]:
        spread = float(np.ptp(rig.translations[:, s], axis=0).max()) if rig.translations.shape[0] else 0.0
        if spread > 1e-3:
            warnings.append(f"joint {rig.names[s]} has animated translation (range {spread:.3g} cm); "
                            "a skeleton with fixed offsets uses its mean, so its world position is approximate")
    roles: dict[str, str] = {}
    if tmap is not None:
        topo = load_topology(tmap.topology)
        canon = {tmap.canonical_name(n): n for n in pr.names}
        roles = {r: canon[n] for r, n in topo.roles.items() if n in canon}
    how = "zero-rotation rest pose"
    G, offsets = pr.global_rot, pr.offsets
    if tmap is not None and tmap.tpose.get("source") == "construct":
        mapped = prune(bvh, tmap)
        if sorted(mapped.source_index) == sorted(src):
            T_map, how = tpose_globals(bvh, tmap, mapped)
            T = T_map[[mapped.source_index.index(s) for s in src]]
            G, offsets = reexpress(pr.global_rot, pr.offsets, parents, T)
    local = global_to_local_numpy(G, parents)
    offsets[0] = 0.0
    skel = Skeleton(tuple(pr.names), tuple(parents), offsets, roles, name or (detected or "full_rig"))
    return skel, local, pr.positions[:, 0].copy(), {"rig": detected, "tpose": how, "warnings": warnings}


def character_skeleton(char_dir_or_tpose_bvh: str | Path, tmap: TopologyMap | str = "mixamo") -> Skeleton:
    """The flowreel22 skeleton of one Mixamo character, from its rest file.

    Accepts the rest file itself (`mixamo/tpose/Aj.bvh.gz`) or the character's motion folder
    (`mixamo/Aj`, whose rest file is `../tpose/Aj.bvh.gz`). Note on the rest files: their HIERARCHY
    (identical to the header of every motion of the character) is the T-pose at zero rotation, but
    the 136 frames they carry are an arms-down idle (upper arms ~80 degrees below horizontal in frame
    0), not a T-pose; so the T-pose is taken from the rest offsets (`tpose.source: zero` in
    mixamo.yaml) and the frames are ignored.
    """
    from flowcore.motion.bvh import read_bvh

    p = Path(char_dir_or_tpose_bvh)
    if p.is_dir():
        cand = [p.parent / "tpose" / f"{p.name}{ext}" for ext in (".bvh.gz", ".bvh")]
        found = [c for c in cand if c.is_file()]
        if not found:
            raise InputError(f"no rest file for character {p.name}; expected {cand[0]}", p)
        p = found[0]
    name = p.name.split(".")[0]
    skel, _, _ = apply_topology(read_bvh(p), tmap, name=name)
    return skel


def measure_pruning_error(bvh: "BVH", tmap: TopologyMap | str | Path, tpose: "BVH | str | Path | None" = None
                          ) -> dict[str, Any]:
    """Max world-position error (cm) of the converted motion vs full-rig FK, over frames and kept
    joints, and where it happens. Inserted joints are checked against the source bone's midpoint."""
    if not isinstance(tmap, TopologyMap):
        tmap = load_map(tmap)
    skel, local, root = apply_topology(bvh, tmap, tpose)
    _, pos = fk_numpy(local, root, skel.offsets, skel.parents)
    pr = prune(bvh, tmap)
    idx = [skel.index(n) for n in pr.names]
    err = np.linalg.norm(pos[:, idx] - pr.positions, axis=-1)  # [T, K]
    t, k = np.unravel_index(int(np.argmax(err)), err.shape) if err.size else (0, 0)
    return {"max_cm": float(err.max()) if err.size else 0.0, "mean_cm": float(err.mean()) if err.size else 0.0,
            "frame": int(t), "joint": pr.names[k], "height_cm": skel.height(),
            "per_joint_max_cm": {n: float(err[:, i].max()) for i, n in enumerate(pr.names)}}
