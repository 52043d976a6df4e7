"""Geometry for instanced drawing: one unit capsule mesh (built with trimesh) and per-instance data.

Every drawable primitive (joint sphere, bone capsule, mannequin ellipsoid/elliptic capsule, contact
disc) is an instance of the *same* mesh: a unit sphere split at its equator, whose upper half is
pushed along the local +Z axis by a per-instance length in the vertex shader. A capsule of any length
and (elliptic) radius, a sphere (length 0) and an ellipsoid (non-uniform scale) are then all one
instanced draw call, and the per-frame work is filling a small float32 array.

Instance record (INSTANCE_FLOATS = 24 float32): model matrix (4x4, column-major: local x, y, z axes
scaled by the radii, then the start point), RGBA colour, extra = (length cm, emissive, 0, 0).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

INSTANCE_FLOATS = 24


@lru_cache(maxsize=4)
def unit_capsule(segments: int = 24, rings: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Vertex array [V, 4] float32 (unit-sphere point xyz, end flag 0/1) and faces [F, 3] uint32.

    Built from trimesh's capsule (height 2, radius 1: cap centres at z = -1 and +1): the end flag is 1
    for the upper cap, whose points are shifted back onto the unit sphere. The normal of every vertex
    is its unit-sphere point (exact for caps and for the cylinder wall).
    """
    import trimesh

    cap = trimesh.creation.capsule(height=2.0, radius=1.0, count=[segments, rings])
    v = np.asarray(cap.vertices, dtype=np.float64)
    end = (v[:, 2] > 0).astype(np.float64)
    p = v.copy()
    p[:, 2] += np.where(end > 0, -1.0, 1.0)
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    verts = np.concatenate([p, end[:, None]], axis=1).astype(np.float32)
    return verts, np.asarray(cap.faces, dtype=np.uint32)


def _normalize(v: np.ndarray, eps: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, eps), n[..., 0]


def bone_frames(z_dir: np.ndarray, side: np.ndarray | None = None) -> np.ndarray:
    """Orthonormal frames [..., 3, 3] (columns x, y, z) with z along `z_dir`; x is `side`
    orthogonalised (or any perpendicular when side is missing/parallel)."""
    z, _ = _normalize(z_dir)
    if side is None:
        side = np.broadcast_to(np.array([1.0, 0.0, 0.0]), z.shape)
    side = np.broadcast_to(side, z.shape)
    x = side - np.sum(side * z, axis=-1, keepdims=True) * z
    xn = np.linalg.norm(x, axis=-1, keepdims=True)
    alt = np.where(np.abs(z[..., 1:2]) < 0.9, np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0]))
    alt = np.cross(alt, z)
    x = np.where(xn > 1e-6, x / np.maximum(xn, 1e-12), _normalize(alt)[0])
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=-1)


def pack_instances(frames: np.ndarray, radii: np.ndarray, starts: np.ndarray, lengths: np.ndarray,
                   colors: np.ndarray, emissive: np.ndarray | float = 0.0) -> np.ndarray:
    """Instance records [..., 24] float32 from frames [..., 3, 3], radii [..., 3] (x, y, cap z),
    start points [..., 3], lengths [...], colours [..., 4]."""
    shape = starts.shape[:-1]
    out = np.zeros(shape + (INSTANCE_FLOATS,), dtype=np.float32)
    axes = frames * radii[..., None, :]             # scale columns
    out[..., 0:3] = axes[..., :, 0]
    out[..., 4:7] = axes[..., :, 1]
    out[..., 8:11] = axes[..., :, 2]
    out[..., 12:15] = starts
    out[..., 15] = 1.0
    out[..., 16:20] = colors
    out[..., 20] = lengths
    out[..., 21] = emissive
    return out


@dataclass
class StickLayout:
    """Which instances a stick figure has: one sphere per joint, one capsule per bone (parent->child)."""

    bone_parent: np.ndarray   # [B]
    bone_child: np.ndarray    # [B]

    @classmethod
    def from_parents(cls, parents: np.ndarray) -> "StickLayout":
        child = np.nonzero(np.asarray(parents) >= 0)[0]
        return cls(bone_parent=np.asarray(parents)[child], bone_child=child)


def stick_instances(pos: np.ndarray, layout: StickLayout, joint_colors: np.ndarray, joint_radius: float,
                    bone_radius: float, alpha: float = 1.0, contacts: np.ndarray | None = None,
                    contact_color: np.ndarray | None = None) -> np.ndarray:
    """Instances [F, J + B, 24] for positions [F, J, 3]: joint spheres then bone capsules.

    Bones take their child joint's colour (so a limb is coloured by its side); zero-length bones get
    zero scale (nothing rasterised) so the instance count stays constant. Contacting joints
    ([F, J] bool) are drawn in `contact_color`, slightly emissive.
    """
    F, J, _ = pos.shape
    rgba = np.concatenate([joint_colors, np.full((J, 1), alpha)], axis=1)
    jcol = np.broadcast_to(rgba, (F, J, 4)).copy()
    jem = np.zeros((F, J), dtype=np.float32)
    if contacts is not None and contact_color is not None:
        jcol[contacts, :3] = contact_color
        jem[contacts] = 0.25
    eye3 = np.broadcast_to(np.eye(3), (F, J, 3, 3))
    spheres = pack_instances(eye3, np.full((F, J, 3), joint_radius), pos, np.zeros((F, J)), jcol, jem)
    a = pos[:, layout.bone_parent]
    b = pos[:, layout.bone_child]
    d = b - a
    L = np.linalg.norm(d, axis=-1)
    fr = bone_frames(d)
    r = np.where(L[..., None] > 1e-6, bone_radius, 0.0) * np.ones((1, 1, 3))
    bcol = np.broadcast_to(rgba[layout.bone_child], (F, len(layout.bone_child), 4))
    bones = pack_instances(fr, r, a, L, bcol)
    return np.concatenate([spheres, bones], axis=1)


def contact_disc_instances(pos: np.ndarray, contacts: np.ndarray, floor_y: float, radius: float,
                           color: np.ndarray) -> np.ndarray:
    """Flat discs [F, J, 24] on the floor under contacting joints (others get zero scale)."""
    F, J, _ = pos.shape
    starts = pos.copy()
    starts[..., 1] = floor_y + 0.05 * radius
    r = np.zeros((F, J, 3))
    r[contacts] = (radius, radius, 0.02 * radius)
    fr = bone_frames(np.broadcast_to(np.array([0.0, 1.0, 0.0]), (F, J, 3)), np.array([1.0, 0.0, 0.0]))
    col = np.broadcast_to(np.append(color, 0.9), (F, J, 4))
    return pack_instances(fr, r, starts, np.zeros((F, J)), col, 0.6)
