"""Rotations for position-only clips: fit a skeleton and local rotations to joint positions.

Why: HumanML3D / KIT / MDM files hold joint positions only, while flowreel edits, retargets and writes
BVH from rotations on a skeleton whose identity pose is the T-pose (flowcore.motion.skeleton). The fit:

1. **Skeleton.** Bone lengths are the median over frames of each parent -> child distance. Rest offsets
   point along the canonical T-pose direction of the parent's role (topology.canonical_direction: spine
   up, arms out to +-X, legs down, feet forward). A joint with several children (pelvis, top of the
   spine) keeps its children's *relative* layout from the first frame (it is one rigid body), turned so
   that its primary child points along the canonical direction and its left - right pair along +X.
2. **Rotations.** Per frame, a multi-child joint's global rotation is the least-squares (Kabsch) fit of
   its rest child vectors to the observed ones; a single-child joint's is the minimal swing from its
   parent's frame that points its bone at the child (no twist about the bone, which positions cannot
   determine); leaves keep their parent's rotation. All vectorised over frames.
3. **Error.** FK of the fitted motion against the input: mean and max joint error in mm. Rigid input
   (SMPL forward kinematics, HumanML3D's processed joints) is reproduced to float precision; model outputs
   whose bone lengths drift come back with that drift as error (the loader warns above 1 cm).

SMPL-22 clips are put on flowreel22 directly (the trees match joint for joint: topologies/smpl22.yaml
is the renaming); KIT-21 on topologies/kit21.yaml; other joint sets on their own names without roles.
Positions in cm, Y up (flowcore.motion.formats.registry.JointClip).
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from flowcore.base.errors import InputError

_EPS = 1e-9


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), _EPS)


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[..., 3, 3] minimal rotations taking directions a [..., 3] to b [..., 3] (Rodrigues; a half turn
    about a perpendicular axis for opposite vectors)."""
    a, b = np.broadcast_arrays(_unit(np.asarray(a, np.float64)), _unit(np.asarray(b, np.float64)))
    v = np.cross(a, b)
    c = np.sum(a * b, axis=-1)
    K = np.zeros(a.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    denom = np.where(c > -1 + 1e-12, 1.0 + c, 1.0)[..., None, None]
    R = np.eye(3) + K + K @ K / denom
    opp = c <= -1 + 1e-12
    if np.any(opp):
        ax = a[opp]
        perp = np.cross(ax, np.where(np.abs(ax[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]]))
        perp = _unit(perp)
        R[opp] = 2.0 * perp[:, :, None] * perp[:, None, :] - np.eye(3)
    return R


def kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """[T, 3, 3] rotations R minimising sum_k |R src[k] - dst[t, k]|^2; src [K, 3], dst [T, K, 3]."""
    H = np.einsum("ki,tkj->tij", src, dst)  # sum_k src_k dst_k^T
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.swapaxes(Vt, -1, -2) @ np.swapaxes(U, -1, -2)))
    D = np.broadcast_to(np.eye(3), H.shape).copy()
    D[:, 2, 2] = np.where(d == 0, 1.0, d)
    return np.swapaxes(Vt, -1, -2) @ D @ np.swapaxes(U, -1, -2)


def _children(parents: Sequence[int]) -> list[list[int]]:
    out: list[list[int]] = [[] for _ in parents]
    for c, p in enumerate(parents):
        if p >= 0:
            out[p].append(c)
    return out


def _rest_offsets(pos: np.ndarray, parents: Sequence[int], names: Sequence[str], roles: dict[str, str]
                  ) -> np.ndarray:
    """[J, 3] T-pose offsets (cm) from positions [T, J, 3]: see step 1 of the module docstring."""
    from flowcore.motion.topology import canonical_direction

    J = len(parents)
    role_of = {v: k for k, v in roles.items()}
    kids = _children(parents)
    par = np.array([max(p, 0) for p in parents])
    vec = pos - pos[:, par]  # [T, J, 3]; row 0 is zero
    length = np.median(np.linalg.norm(vec, axis=-1), axis=0)
    off = np.zeros((J, 3))
    bone_dir = np.zeros((J, 3))  # rest direction of the bone into each joint
    for j in range(J):
        ch = kids[j]
        if not ch:
            continue
        role = role_of.get(names[j], "")
        canon = canonical_direction(role) if role else None
        if len(ch) == 1:
            d = canon if canon is not None else (bone_dir[j] if j > 0 and np.any(bone_dir[j]) else _unit(vec[0, ch[0]]))
            off[ch[0]] = d * length[ch[0]]
            bone_dir[ch[0]] = d
            continue
        cluster = _unit(vec[0, ch]) * length[ch, None]
        Q = _cluster_to_tpose(cluster, [names[c] for c in ch], [role_of.get(names[c], "") for c in ch], canon)
        off[ch] = cluster @ Q.T
        for c in ch:
            bone_dir[c] = _unit(off[c])
    return off


def _cluster_to_tpose(cluster: np.ndarray, names: list[str], roles: list[str], canon: np.ndarray | None
                      ) -> np.ndarray:
    """Rotation turning a multi-child joint's child vectors [K, 3] (frame 0) into the T-pose: its
    primary child (a spine / neck / head role, else the first) along `canon` (default up), the
    left - right children along +X."""
    up = np.array([0.0, 1.0, 0.0]) if canon is None else canon
    prim = next((k for k, r in enumerate(roles) if r.startswith("spine") or r in ("neck", "head")), 0)
    left = next((k for k, r in enumerate(roles) if r.startswith("left_")), None)
    right = next((k for k, r in enumerate(roles) if r.startswith("right_")), None)
    R = rotation_between(cluster[prim], up)
    if left is not None and right is not None:
        lat = R @ (cluster[left] - cluster[right])
        lat = lat - up * (lat @ up)
        want = np.array([1.0, 0.0, 0.0]) - up * up[0]
        if np.linalg.norm(lat) > _EPS and np.linalg.norm(want) > _EPS:
            R = rotation_between(lat, want) @ R
    return R


def fit_rotations(pos: np.ndarray, parents: Sequence[int], offsets: np.ndarray) -> np.ndarray:
    """[T, J, 3, 3] global rotations reproducing bone directions of `pos` [T, J, 3] on `offsets`."""
    T, J = pos.shape[:2]
    kids = _children(parents)
    G = np.broadcast_to(np.eye(3), (T, J, 3, 3)).copy()
    for j in range(J):
        ch = kids[j]
        Gp = G[:, parents[j]] if parents[j] >= 0 else np.broadcast_to(np.eye(3), (T, 3, 3))
        if not ch:
            G[:, j] = Gp
        elif len(ch) == 1:
            d = pos[:, ch[0]] - pos[:, j]
            cur = np.einsum("tij,j->ti", Gp, offsets[ch[0]])
            G[:, j] = rotation_between(cur, d) @ Gp
        else:
            G[:, j] = kabsch(offsets[ch], pos[:, ch] - pos[:, j:j + 1])
    return G


def _local(G: np.ndarray, parents: Sequence[int]) -> np.ndarray:
    L = G.copy()
    for j, p in enumerate(parents):
        if p >= 0:
            L[:, j] = np.swapaxes(G[:, p], -1, -2) @ G[:, j]
    return L


def _on_topology(clip: Any) -> tuple[np.ndarray, tuple[str, ...], tuple[int, ...], dict[str, str], str]:
    """(positions in the target joint order, names, parents, roles, skeleton name) for a JointClip."""
    from flowcore.motion.topology import load_map, load_topology

    if clip.skeleton == "smpl22":
        rename = load_map("smpl22").rename
        topo = load_topology("flowreel22")
        src = {rename[n]: k for k, n in enumerate(clip.joint_names)}
        order = [src[n] for n in topo.joint_names]
        return clip.positions[:, order], topo.joint_names, topo.parents, dict(topo.roles), "smpl22_fit"
    if clip.skeleton == "kit21":
        topo = load_topology("kit21")
        return clip.positions, topo.joint_names, topo.parents, dict(topo.roles), "kit21_fit"
    return clip.positions, tuple(clip.joint_names), tuple(clip.parents), {}, f"{clip.skeleton or 'joints'}_fit"


def fit_clip(clip: Any, path: Any = None) -> tuple[Any, dict]:
    """(Motion, {"mean_mm", "max_mm", "frames", "joints"}) for a JointClip (positions cm, Y up);
    `path` names the file in errors."""
    from flowcore.motion.kinematics import fk_numpy
    from flowcore.motion.motion import Motion
    from flowcore.motion.skeleton import Skeleton

    pos = np.asarray(clip.positions, dtype=np.float64)
    if pos.ndim != 3 or pos.shape[-1] != 3 or pos.shape[0] < 1:
        raise InputError(f"joint positions must be [T, J, 3], got {list(pos.shape)}", path)
    if not np.all(np.isfinite(pos)):
        raise InputError("joint positions contain NaN or infinity", path)
    pos, names, parents, roles, skname = _on_topology(clip)
    offsets = _rest_offsets(pos, parents, names, roles)
    if np.any(np.linalg.norm(offsets[1:], axis=-1) < 1e-6):
        bad = [names[j] for j in range(1, len(names)) if np.linalg.norm(offsets[j]) < 1e-6]
        raise InputError(f"joints {bad[:6]} sit on their parents in every frame: not a skeleton", path)
    G = fit_rotations(pos, parents, offsets)
    local = _local(G, parents)
    sk = Skeleton(names, parents, offsets, roles, skname)
    motion = Motion(sk, local, pos[:, 0].copy(), float(clip.fps), {"fitted_from": clip.skeleton or "joints"})
    _, fk = fk_numpy(local, pos[:, 0], offsets, parents)
    err = np.linalg.norm(fk - pos, axis=-1) * 10.0  # cm -> mm
    fit = {"mean_mm": float(err.mean()), "max_mm": float(err.max()), "frames": int(pos.shape[0]),
           "joints": int(pos.shape[1])}
    return motion, fit
