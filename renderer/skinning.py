"""User meshes (OBJ/GLB/PLY/... via trimesh) bound to a skeleton and posed per frame on the GPU.

Binding: every vertex gets up to 4 joints and weights from its distance to the bones of the rest
pose ("automatic weights by bone distance"): mode="rigid" uses the nearest bone only (each part
moves rigidly with one joint), mode="lbs" blends the nearest bones with inverse-distance^4 weights
(linear blend skinning). A bone is the segment from a joint to its child and belongs to the joint
(the joint's rotation moves it).

Posing: joint j's transform is B_j = [R_j | p_j - R_j p_j_rest]. R_j is the joint's global rotation
relative to the rest pose when the Character has `rotations`; otherwise it is derived from positions
(bone direction plus the body's left-right axis), which loses twist about the bone.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from renderer.errors import RenderInputError
from renderer.geometry import bone_frames
from renderer.mannequin import side_axis
from renderer.settings import RGB

MAX_VERTICES = 2_000_000


def _segments(rest: np.ndarray, parents: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bone segments (start [S, 3], end [S, 3], owner joint [S]); leaves get a point segment."""
    J = len(parents)
    starts, ends, owners = [], [], []
    has_child = np.zeros(J, dtype=bool)
    for j, p in enumerate(parents):
        if p >= 0:
            has_child[p] = True
            starts.append(rest[p])
            ends.append(rest[j])
            owners.append(p)
    for j in range(J):
        if not has_child[j]:
            starts.append(rest[j])
            ends.append(rest[j])
            owners.append(j)
    return np.asarray(starts), np.asarray(ends), np.asarray(owners, dtype=np.int64)


def _point_segment_distance(v: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distances [V, S] from points [V, 3] to segments a->b [S, 3]."""
    ab = b - a
    den = np.maximum(np.sum(ab * ab, axis=1), 1e-12)
    t = np.clip(((v[:, None, :] - a[None]) * ab[None]).sum(-1) / den[None], 0.0, 1.0)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(v[:, None, :] - closest, axis=-1)


def automatic_weights(vertices: np.ndarray, rest: np.ndarray, parents: np.ndarray, mode: str = "lbs",
                      k: int = 4, power: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    """(joints [V, 4] int32, weights [V, 4] float32) from bone distances in the rest pose."""
    a, b, owner = _segments(rest, parents)
    V = len(vertices)
    joints = np.zeros((V, 4), dtype=np.int32)
    weights = np.zeros((V, 4), dtype=np.float32)
    chunk = max(1, 4_000_000 // max(1, len(a)))
    for s in range(0, V, chunk):
        d = _point_segment_distance(vertices[s:s + chunk], a, b)
        # best distance per owner joint (a joint can own several bones)
        J = len(parents)
        per = np.full((d.shape[0], J), np.inf)
        np.minimum.at(per.T, owner, d.T)
        order = np.argsort(per, axis=1)[:, :k]
        dk = np.take_along_axis(per, order, axis=1)
        if mode == "rigid":
            joints[s:s + chunk, 0] = order[:, 0]
            weights[s:s + chunk, 0] = 1.0
            continue
        dmin = np.maximum(dk[:, :1], 1e-3)
        w = (dmin / np.maximum(dk, 1e-3)) ** power
        w[~np.isfinite(dk)] = 0.0
        w[w < 0.05] = 0.0
        w /= w.sum(axis=1, keepdims=True)
        n = order.shape[1]
        joints[s:s + chunk, :n] = order
        weights[s:s + chunk, :n] = w
    return joints, weights


def _child_direction(pos: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """Per joint [..., J, 3]: mean direction to its children, or from its parent for leaves."""
    J = len(parents)
    d = np.zeros(pos.shape)
    cnt = np.zeros(J)
    for j, p in enumerate(parents):
        if p >= 0:
            d[..., p, :] += pos[..., j, :] - pos[..., p, :]
            cnt[p] += 1
    for j, p in enumerate(parents):
        if cnt[j] == 0:
            d[..., j, :] = (pos[..., j, :] - pos[..., p, :]) if p >= 0 else np.array([0.0, 1.0, 0.0])
    return d


def mesh_up_to_y(vertices: np.ndarray, up: str = "y", path: Any = None) -> np.ndarray:
    """Vertices [V, 3] -> Y-up: "y" unchanged, "z" rotated by -90 degrees about X ((x, y, z) ->
    (x, z, -y): a Z-up model standing on z = 0 stands on y = 0), "auto" = "z" when the Z extent is
    more than twice the Y extent (a standing figure in a Z-up file), with a warning naming `path`."""
    import warnings

    if up not in ("auto", "y", "z"):
        raise RenderInputError(f"mesh up axis {up!r}; expected auto, y or z")
    v = np.asarray(vertices, dtype=np.float64)
    if up == "auto" and len(v):
        ext = v.max(axis=0) - v.min(axis=0)
        if ext[2] > 2.0 * ext[1]:
            warnings.warn(f"{path or 'mesh'}: the mesh is {ext[2]:.3g} tall along Z but {ext[1]:.3g} along Y: "
                          "taken as Z-up and rotated upright (pass --mesh-up y to use it as is)", UserWarning,
                          stacklevel=3)
            up = "z"
    if up != "z":
        return v
    return np.stack([v[:, 0], v[:, 2], -v[:, 1]], axis=1)


@dataclass
class MeshBinding:
    """A mesh in the rest pose (cm, same frame as `rest_positions`) with skinning weights."""

    vertices: np.ndarray      # [V, 3]
    faces: np.ndarray         # [F, 3]
    normals: np.ndarray       # [V, 3]
    joints: np.ndarray        # [V, 4] int32
    weights: np.ndarray       # [V, 4] float32
    rest_positions: np.ndarray  # [J, 3]
    parents: np.ndarray       # [J]
    mode: str = "lbs"
    color: RGB | None = None
    sides: np.ndarray | None = None
    _rest_frames: np.ndarray | None = field(default=None, repr=False)

    @classmethod
    def from_mesh(cls, mesh: Any, rest_positions: np.ndarray, parents: Sequence[int], mode: str = "lbs",
                  fit: str = "none", scale: float = 1.0, offset: Sequence[float] = (0.0, 0.0, 0.0),
                  color: RGB | None = None, sides: Sequence[str] | None = None, up: str = "y") -> "MeshBinding":
        """Bind a trimesh.Trimesh or a mesh file (OBJ/GLB/PLY/STL/OFF...) to a skeleton's rest pose.

        `up`: the mesh's up axis, "y" (as is), "z" (Z-up, e.g. an OBJ/PLY/STL from a Z-up tool: rotated
        by -90 degrees about X, (x, y, z) -> (x, z, -y)) or "auto" (Z-up when its Z extent is more
        than twice its Y extent, with a warning). fit="bbox" then scales and moves the mesh so its
        bounding box matches the rest skeleton's (height, floor contact, centred on the root);
        otherwise `scale` and `offset` (cm) apply.
        """
        import trimesh

        if mode not in ("rigid", "lbs"):
            raise RenderInputError(f"mesh binding mode={mode!r}; expected rigid or lbs")
        if isinstance(mesh, (str, Path)):
            path = Path(mesh)
            if not path.is_file():
                raise RenderInputError(f"{path}: mesh file not found")
            try:
                m = trimesh.load(str(path), force="mesh", process=True)
            except Exception as exc:
                raise RenderInputError(f"{path}: cannot read mesh ({exc}); expected OBJ, GLB/GLTF, PLY, STL or OFF") from exc
            if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
                raise RenderInputError(f"{path}: no triangles found")
        else:
            m = mesh
        v = mesh_up_to_y(np.asarray(m.vertices, dtype=np.float64), up, mesh if isinstance(mesh, (str, Path)) else None)
        v = v * float(scale) + np.asarray(offset, dtype=np.float64)
        if len(v) > MAX_VERTICES:
            raise RenderInputError(f"mesh has {len(v)} vertices; the limit is {MAX_VERTICES}")
        rest = np.asarray(rest_positions, dtype=np.float64)
        par = np.asarray(parents, dtype=np.int64)
        if rest.shape != (len(par), 3):
            raise RenderInputError("rest_positions must be [J, 3] matching parents")
        if fit == "bbox":
            lo, hi = v.min(axis=0), v.max(axis=0)
            sk_lo, sk_hi = rest.min(axis=0), rest.max(axis=0)
            sk_h = (sk_hi[1] - sk_lo[1]) * 1.08  # joints stop below the head top
            k = sk_h / max(hi[1] - lo[1], 1e-9)
            v = (v - np.array([(lo[0] + hi[0]) / 2, lo[1], (lo[2] + hi[2]) / 2])) * k
            v += np.array([rest[0, 0], sk_lo[1] - 0.02 * sk_h, rest[0, 2]])
        elif fit != "none":
            raise RenderInputError(f"fit={fit!r}; expected none or bbox")
        faces = np.asarray(m.faces, dtype=np.uint32)
        tm = trimesh.Trimesh(v, faces, process=False)
        normals = np.asarray(tm.vertex_normals, dtype=np.float64)
        joints, weights = automatic_weights(v, rest, par, mode)
        return cls(vertices=v, faces=faces, normals=normals, joints=joints, weights=weights, rest_positions=rest,
                   parents=par, mode=mode, color=color,
                   sides=None if sides is None else np.asarray(sides))

    @classmethod
    def from_weights(cls, vertices: np.ndarray, faces: np.ndarray, weights: np.ndarray, rest_positions: np.ndarray,
                     parents: Sequence[int], color: RGB | None = None) -> "MeshBinding":
        """Bind a mesh that brings its own skinning weights [V, J] (e.g. an SMPL body: the model's
        LBS weights), vertices [V, 3] in the rest pose of `rest_positions` [J, 3], same units. The 4
        largest weights per vertex are kept and renormalised (the GPU path blends 4 joints)."""
        import trimesh

        v = np.asarray(vertices, dtype=np.float64)
        w = np.asarray(weights, dtype=np.float64)
        rest = np.asarray(rest_positions, dtype=np.float64)
        par = np.asarray(parents, dtype=np.int64)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) > MAX_VERTICES:
            raise RenderInputError(f"vertices must be [V, 3] with V <= {MAX_VERTICES}, got {v.shape}")
        if w.shape != (len(v), len(par)) or rest.shape != (len(par), 3):
            raise RenderInputError(f"weights must be [V, J] = {[len(v), len(par)]} and rest_positions [J, 3], "
                                   f"got {list(w.shape)} and {list(rest.shape)}")
        f = np.asarray(faces)
        if f.ndim != 2 or f.shape[1] != 3 or (f.size and (f.min() < 0 or f.max() >= len(v))):
            raise RenderInputError("faces must be [F, 3] vertex indices")
        k = min(4, len(par))
        order = np.argsort(-w, axis=1)[:, :k]
        top = np.take_along_axis(w, order, axis=1)
        top = np.maximum(top, 0.0)
        top /= np.maximum(top.sum(axis=1, keepdims=True), 1e-12)
        joints = np.zeros((len(v), 4), dtype=np.int32)
        wts = np.zeros((len(v), 4), dtype=np.float32)
        joints[:, :k], wts[:, :k] = order, top
        normals = np.asarray(trimesh.Trimesh(v, f, process=False).vertex_normals, dtype=np.float64)
        return cls(vertices=v, faces=f.astype(np.uint32), normals=normals, joints=joints, weights=wts,
                   rest_positions=rest, parents=par, mode="lbs", color=color)

    def upload(self, engine: Any) -> Any:
        return engine.make_mesh(self.vertices, self.normals, self.faces, self.joints, self.weights,
                                len(self.parents))

    def _frames(self, pos: np.ndarray, sides: np.ndarray | None) -> np.ndarray:
        sd = sides if sides is not None else (self.sides if self.sides is not None else np.full(len(self.parents), "C"))
        lr = side_axis(pos[None], sd == "L", sd == "R")[0]
        return bone_frames(_child_direction(pos, self.parents), lr[None, :])

    def bone_matrices(self, positions: np.ndarray, rotations: np.ndarray | None = None,
                      sides: np.ndarray | None = None) -> np.ndarray:
        """[J, 4, 4] float32 transforms taking rest-pose vertices to the pose `positions` [J, 3]."""
        if rotations is None:
            if self._rest_frames is None:
                self._rest_frames = self._frames(self.rest_positions, sides)
            R = self._frames(positions, sides) @ np.transpose(self._rest_frames, (0, 2, 1))
        else:
            R = rotations
        M = np.zeros((len(self.parents), 4, 4))
        M[:, :3, :3] = R
        M[:, :3, 3] = positions - np.einsum("jab,jb->ja", R, self.rest_positions)
        M[:, 3, 3] = 1.0
        return M.astype(np.float32)

    def pose_vertices(self, positions: np.ndarray, rotations: np.ndarray | None = None,
                      sides: np.ndarray | None = None) -> np.ndarray:
        """CPU reference of the GPU skinning: posed vertices [V, 3] (for tests and exports)."""
        B = self.bone_matrices(positions, rotations, sides).astype(np.float64)
        vh = np.concatenate([self.vertices, np.ones((len(self.vertices), 1))], axis=1)
        out = np.zeros((len(self.vertices), 3))
        for i in range(4):
            w = self.weights[:, i:i + 1].astype(np.float64)
            out += w * np.einsum("vab,vb->va", B[self.joints[:, i]], vh)[:, :3]
        return out


def mannequin_mesh(rest_positions: np.ndarray, parents: Sequence[int], joint_names: Sequence[str] | None,
                   sides: Sequence[str], height: float) -> Any:
    """The mannequin (capsules/ellipsoids of renderer.mannequin) in the rest pose as one trimesh,
    e.g. to export or as a test mesh for binding."""
    import trimesh

    from renderer.geometry import unit_capsule
    from renderer.mannequin import MannequinLayout, mannequin_instances

    lay = MannequinLayout.build(np.asarray(parents), None if joint_names is None else list(joint_names),
                                np.asarray(sides), np.asarray(rest_positions), height)
    inst = mannequin_instances(np.asarray(rest_positions)[None], lay, np.ones((len(parents), 3)))[0]
    verts, faces = unit_capsule(24, 12)
    parts = []
    for rec in inst.astype(np.float64):
        M = rec[:16].reshape(4, 4).T
        axis = M[:3, 2] / max(np.linalg.norm(M[:3, 2]), 1e-12)
        p = (M[:3, :3] @ verts[:, :3].T).T + M[:3, 3] + verts[:, 3:4] * rec[20] * axis
        parts.append(trimesh.Trimesh(p, faces, process=False))
    return trimesh.util.concatenate(parts)
