"""The `Skeleton`: joint names, parents, T-pose offsets (cm) and semantic roles.

Convention (ARCHITECTURE.md): Y up, right-handed, the character faces +Z in its T-pose, so its
left side is +X. `offsets[j]` is joint j's position relative to its parent, expressed in the
parent's frame, *in the T-pose*: identity local rotations for every joint reproduce the T-pose.
This is what makes rotations comparable between characters and datasets (the T-pose maps to
identity for every rig, see `flowcore.motion.topology`).

Roles name the joints that later code needs without knowing a rig's naming scheme
(`skeleton.index("left_ankle")`): `pelvis`, `spine0`, `spine1`, ... (the spine chain from the
pelvis upwards, `neck` excluded), `neck`, `head`, and per side `left_/right_` + `shoulder`
(clavicle), `arm` (upper arm), `elbow`, `wrist`, `hip`, `knee`, `ankle`, `toe`.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Mapping

import numpy as np

SIDE_ROLES = ("shoulder", "arm", "elbow", "wrist", "hip", "knee", "ankle", "toe")
CENTER_ROLES = ("pelvis", "neck", "head")
# The four foot-contact joints, in the order of every contact array (heel = ankle joint, toe = toe joint).
CONTACT_ROLES = ("left_ankle", "left_toe", "right_ankle", "right_toe")
#: Every role name a skeleton may carry, besides `spine0`, `spine1`, ... (any count).
ROLE_NAMES: tuple[str, ...] = CENTER_ROLES + tuple(
    f"{side}_{r}" for side in ("left", "right") for r in SIDE_ROLES
)
_SPINE_RE = re.compile(r"^spine(\d+)$")

# Name-based left/right pairing for joints without roles (fingers, sleeves of full rigs).
_SIDE_PATTERNS = (
    (re.compile(r"Left"), "Right"), (re.compile(r"Right"), "Left"),
    (re.compile(r"_L$"), "_R"), (re.compile(r"_R$"), "_L"),
    (re.compile(r"^L(?=[A-Z_])"), "R"), (re.compile(r"^R(?=[A-Z_])"), "L"),
    (re.compile(r"left"), "right"), (re.compile(r"right"), "left"),
)


def is_role(name: str) -> bool:
    """True for a known role name (including `spine<k>`)."""
    return name in ROLE_NAMES or _SPINE_RE.match(name) is not None


@dataclass(frozen=True, eq=False)
class Skeleton:
    """An articulated skeleton in its T-pose.

    joint_names [J], parents [J] (parents[0] == -1, parents[j] < j), offsets [J, 3] float64 cm
    (T-pose, parent frame; offsets[0] is ignored by FK, which takes the root position directly,
    and is zero for skeletons built by flowreel), roles {role: joint name}.
    """

    joint_names: tuple[str, ...]
    parents: tuple[int, ...]
    offsets: np.ndarray
    roles: Mapping[str, str] = field(default_factory=dict)
    name: str = ""

    def __post_init__(self) -> None:
        names = tuple(str(n) for n in self.joint_names)
        parents = tuple(int(p) for p in self.parents)
        offsets = np.array(self.offsets, dtype=np.float64, copy=True)
        J = len(names)
        if J == 0:
            raise ValueError("a skeleton needs at least one joint")
        if len(parents) != J or offsets.shape != (J, 3):
            raise ValueError(f"skeleton {self.name!r}: {J} names, {len(parents)} parents, offsets {offsets.shape}; "
                             f"expected {J} parents and offsets ({J}, 3)")
        if len(set(names)) != J:
            dup = sorted({n for n in names if names.count(n) > 1})
            raise ValueError(f"skeleton {self.name!r}: duplicate joint names {dup}")
        if parents[0] != -1 or any(not (0 <= p < j) for j, p in enumerate(parents) if j > 0):
            raise ValueError(f"skeleton {self.name!r}: parents must satisfy parents[0] == -1 and "
                             f"0 <= parents[j] < j, got {parents}")
        if not np.all(np.isfinite(offsets)):
            raise ValueError(f"skeleton {self.name!r}: offsets contain NaN or inf")
        roles = {}
        for role, joint in dict(self.roles).items():
            if not is_role(role):
                raise ValueError(f"skeleton {self.name!r}: unknown role {role!r}; expected one of "
                                 f"{', '.join(ROLE_NAMES)} or spine0, spine1, ...")
            if joint not in names:
                raise ValueError(f"skeleton {self.name!r}: role {role!r} names joint {joint!r}, "
                                 "which is not in the skeleton")
            roles[str(role)] = str(joint)
        offsets.setflags(write=False)
        object.__setattr__(self, "joint_names", names)
        object.__setattr__(self, "parents", parents)
        object.__setattr__(self, "offsets", offsets)
        object.__setattr__(self, "roles", MappingProxyType(roles))
        object.__setattr__(self, "_index", {n: i for i, n in enumerate(names)})

    # ------------------------------------------------------------------ basic queries
    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    def __len__(self) -> int:
        return len(self.joint_names)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Skeleton):
            return NotImplemented
        return (self.joint_names == other.joint_names and self.parents == other.parents
                and dict(self.roles) == dict(other.roles) and self.name == other.name
                and np.array_equal(self.offsets, other.offsets))

    __hash__ = None  # type: ignore[assignment]  # holds an array

    def __repr__(self) -> str:
        return f"Skeleton(name={self.name!r}, J={self.num_joints}, height={self.height():.1f} cm)"

    def index(self, name_or_role: str) -> int:
        """Index of a joint given its name or its role (names take precedence)."""
        i = self._index.get(name_or_role)  # type: ignore[attr-defined]
        if i is not None:
            return i
        joint = self.roles.get(name_or_role)
        if joint is not None:
            return self._index[joint]  # type: ignore[attr-defined]
        raise KeyError(f"skeleton {self.name!r} has no joint or role {name_or_role!r}; "
                       f"joints: {', '.join(self.joint_names)}; roles: {', '.join(sorted(self.roles))}")

    def has(self, name_or_role: str) -> bool:
        return name_or_role in self._index or name_or_role in self.roles  # type: ignore[attr-defined]

    def children(self, j: int) -> list[int]:
        """Indices of joint j's direct children."""
        return [c for c, p in enumerate(self.parents) if p == j]

    def spine_chain(self) -> list[int]:
        """Indices of the roles spine0, spine1, ... in order (empty when none is assigned)."""
        items = sorted((int(m.group(1)), j) for r, j in self.roles.items() if (m := _SPINE_RE.match(r)))
        return [self.index(j) for _, j in items]

    def role_of(self, j: int) -> str | None:
        """The role of joint j, or None."""
        name = self.joint_names[j]
        for role, joint in self.roles.items():
            if joint == name:
                return role
        return None

    # ------------------------------------------------------------------ geometry
    def rest_positions(self) -> np.ndarray:
        """[J, 3] world positions (cm) of the T-pose with the root at the origin."""
        pos = np.zeros((self.num_joints, 3))
        for j, p in enumerate(self.parents):
            if p >= 0:
                pos[j] = pos[p] + self.offsets[j]
        return pos

    def bone_lengths(self) -> np.ndarray:
        """[J] length (cm) of the bone from each joint's parent to it; 0 for the root."""
        lengths = np.linalg.norm(self.offsets, axis=-1)
        lengths[0] = 0.0
        return lengths

    def height(self) -> float:
        """Character height in cm: vertical extent of the T-pose joints (head joint to lowest foot
        joint). Joints only, no head-top end site, so it is a little below the real stature; used
        to scale thresholds and errors, where only consistency between characters matters."""
        y = self.rest_positions()[:, 1]
        return float(y.max() - y.min())

    def has_contact_joints(self) -> bool:
        """Whether every contact role (CONTACT_ROLES: ankles and toes) maps to a joint."""
        return all(self.has(r) for r in CONTACT_ROLES)

    def contact_joints(self) -> list[int]:
        """Joint indices of the contact roles, in CONTACT_ROLES order (the 4 contact channels)."""
        return [self.index(r) for r in CONTACT_ROLES]

    def hip_height(self) -> float:
        """T-pose root (hip) height above the lowest foot joint (ankle or toe), cm.

        The one measure of a character's size: the scale-aware features are expressed in units of
        it (flowcore.model.features), and the Copy baseline scales root translation by its ratio."""
        rest = self.rest_positions()
        feet = [self.index(r) for r in CONTACT_ROLES if self.has(r)]
        low = rest[feet, 1].min() if feet else rest[:, 1].min()
        h = float(rest[0, 1] - low)
        if not h > 1e-6:
            raise ValueError(f"skeleton {self.name!r}: the root is not above the feet in the T-pose (hip height {h:g} cm)")
        return h

    def mirror_map(self) -> np.ndarray:
        """[J] int: index of each joint's left/right counterpart (itself for centre joints).

        Role pairs (`left_x` <-> `right_x`) first, then names (Left/Right, _L/_R, L/R prefixes);
        a joint whose mirrored name does not exist maps to itself."""
        mirror = np.arange(self.num_joints)
        for role, joint in self.roles.items():
            if role.startswith("left_"):
                other = self.roles.get("right_" + role[5:])
                if other is not None:
                    a, b = self.index(joint), self.index(other)
                    mirror[a], mirror[b] = b, a
        role_joints = set(self.roles.values())
        for j, name in enumerate(self.joint_names):
            if name in role_joints:
                continue
            for pat, repl in _SIDE_PATTERNS:
                if pat.search(name):
                    cand = pat.sub(repl, name, count=1)
                    k = self._index.get(cand)  # type: ignore[attr-defined]
                    if k is not None:
                        mirror[j] = k
                    break
        return mirror

    # ------------------------------------------------------------------ derived skeletons
    def with_offsets(self, offsets: np.ndarray, name: str | None = None) -> "Skeleton":
        """Same topology and roles, new T-pose offsets [J, 3]."""
        return Skeleton(self.joint_names, self.parents, offsets, self.roles, self.name if name is None else name)

    def scaled(self, factor: float, name: str | None = None) -> "Skeleton":
        """Uniformly scaled copy (all bone lengths times `factor`)."""
        return self.with_offsets(self.offsets * float(factor), name)

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict (checkpoints, .npz meta). Offsets as nested lists of floats (cm)."""
        return {
            "name": self.name,
            "joint_names": list(self.joint_names),
            "parents": list(self.parents),
            "offsets": [[float(v) for v in row] for row in self.offsets],
            "roles": dict(self.roles),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "Skeleton":
        """Inverse of `to_dict`; raises ValueError naming the missing/invalid key."""
        try:
            return cls(tuple(d["joint_names"]), tuple(d["parents"]), np.asarray(d["offsets"], dtype=np.float64),
                       dict(d.get("roles", {})), str(d.get("name", "")))
        except KeyError as exc:
            raise ValueError(f"skeleton dict lacks key {exc.args[0]!r}; "
                             "expected joint_names, parents, offsets") from None

    def to_json(self) -> str:
        return json.dumps(self.to_dict())

    @classmethod
    def from_json(cls, text: str) -> "Skeleton":
        return cls.from_dict(json.loads(text))
