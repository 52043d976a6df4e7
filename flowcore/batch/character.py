"""The one bridge from a flowcore Motion to the renderer's arrays (renderer.Character).

The renderer knows nothing of flowcore (it draws joint positions, parents, meshes); this is where a
Motion's FK positions, sides, contacts and rotations are handed over. Used by the runner, the study
builder and `flowreel render`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from flowcore.motion.skeleton import CONTACT_ROLES


def motion_to_character(motion: Any, label: str = "", color: Any = None, style: str = "stick",
                        mesh: Any = None, opacity: float = 1.0) -> Any:
    """A flowcore Motion as a renderer.Character: positions via FK, sides from the skeleton's roles
    (falling back to joint names), foot contacts on the ankle/toe joints, rotations for meshes."""
    import numpy as np

    from renderer import Character
    from renderer.scene import side_from_name

    sk = motion.skeleton
    G, P = motion.forward()
    sides = [side_from_name(n) for n in sk.joint_names]
    for role, name in sk.roles.items():
        if role.startswith("left_"):
            sides[sk.index(name)] = "L"
        elif role.startswith("right_"):
            sides[sk.index(name)] = "R"
    contacts, cj = None, None
    if motion.contacts is not None and sk.has_contact_joints():
        contacts = np.asarray(motion.contacts, dtype=bool)
        cj = sk.contact_joints()
    return Character(positions=P, parents=list(sk.parents), fps=motion.fps, joint_names=list(sk.joint_names),
                     sides=sides, contacts=contacts, contact_joints=cj, label=label, color=color,
                     rotations=G if (style == "mesh" or mesh is not None) else None,
                     rest_positions=sk.rest_positions(), style=style, mesh=mesh, opacity=opacity)


def motion_file_arrays(path: str | Path) -> dict[str, Any]:
    """The arrays a render or a plot needs, read straight from a motion .npz as the runner writes it
    (no pickles, no FK): positions [T, J, 3] cm, parents, fps, contacts [T, 4] and the contact joints'
    indices (None when the skeleton lacks a contact role)."""
    with np.load(path, allow_pickle=False) as z:
        out: dict[str, Any] = {k: z[k] for k in ("positions", "parents", "fps", "contacts", "joint_names") if k in z}
        roles = json.loads(str(z["roles"])) if "roles" in z else {}
    names = [str(n) for n in out.get("joint_names", [])]
    cols = [roles.get(r) for r in CONTACT_ROLES]  # contact columns -> joint indices
    out["contact_joints"] = [names.index(c) for c in cols] if all(c in names for c in cols) else None
    return out


def character_from_arrays(a: dict[str, Any], label: str = "", color: Any = None, style: str = "stick") -> Any:
    """A renderer.Character from `motion_file_arrays` (contacts drawn only when their joints are known)."""
    from renderer import Character

    contacts = a.get("contacts") if a.get("contact_joints") is not None else None
    return Character(positions=a["positions"], parents=a["parents"], fps=float(a["fps"]),
                     joint_names=[str(n) for n in a.get("joint_names", [])] or None, label=label,
                     contacts=contacts, contact_joints=a.get("contact_joints") if contacts is not None else None,
                     color=color, style=style)
