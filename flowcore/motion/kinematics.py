"""Forward kinematics and analytic two-bone IK, batched over any leading dims, in torch.

Conventions: joints are topologically ordered (parents[j] < j, parents[0] == -1);
global_rot[j] = global_rot[parent] @ local_rot[j];
pos[j] = pos[parent] + global_rot[parent] @ offset[j]; the root position is given directly (cm).
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F

from flowcore.motion.rotations import rotation_between

Tensor = torch.Tensor


def forward_kinematics(
    local_rot: Tensor, root_pos: Tensor, offsets: Tensor, parents: Sequence[int]
) -> tuple[Tensor, Tensor]:
    """local_rot [..., J, 3, 3], root_pos [..., 3], offsets [J, 3] or [..., J, 3]
    -> (global_rot [..., J, 3, 3], positions [..., J, 3])."""
    J = local_rot.shape[-3]
    offsets = offsets.to(local_rot.dtype).expand(*local_rot.shape[:-3], J, 3)
    g_rot: list[Tensor] = []
    pos: list[Tensor] = []
    for j in range(J):
        p = parents[j]
        if p < 0:
            g_rot.append(local_rot[..., j, :, :])
            pos.append(root_pos)
        else:
            if p >= j:
                raise ValueError(f"joints must be topologically ordered: parent {p} of joint {j}")
            g_rot.append(g_rot[p] @ local_rot[..., j, :, :])
            pos.append(pos[p] + (g_rot[p] @ offsets[..., j, :, None])[..., 0])
    return torch.stack(g_rot, dim=-3), torch.stack(pos, dim=-2)


def global_to_local(global_rot: Tensor, parents: Sequence[int]) -> Tensor:
    """global_rot [..., J, 3, 3] -> local_rot [..., J, 3, 3] (inverse of the rotation part of FK)."""
    local = global_rot.clone()
    for j, p in enumerate(parents):
        if p >= 0:
            local[..., j, :, :] = global_rot[..., p, :, :].transpose(-1, -2) @ global_rot[..., j, :, :]
    return local


def _perp_unit(v: Tensor, d: Tensor, eps: float) -> tuple[Tensor, Tensor]:
    """Component of v perpendicular to unit d, normalised; and its length before normalising."""
    p = v - (v * d).sum(-1, keepdim=True) * d
    n = p.norm(dim=-1, keepdim=True)
    return p / n.clamp(min=eps), n


def _any_perp(d: Tensor) -> Tensor:
    """A unit vector perpendicular to unit d (for degenerate bend planes)."""
    helper = torch.zeros_like(d)
    helper[..., 0] = 1.0
    alt = torch.zeros_like(d)
    alt[..., 1] = 1.0
    helper = torch.where(d[..., :1].abs() < 0.9, helper, alt)
    return F.normalize(torch.cross(d, helper, dim=-1), dim=-1)


def two_bone_ik(
    a: Tensor, b: Tensor, c: Tensor, target: Tensor, pole: Tensor | None = None, eps: float = 1e-6
) -> tuple[Tensor, Tensor]:
    """Analytic two-bone IK (hip a -> knee b -> ankle c), all [..., 3] world positions (cm).

    Returns (R_a, R_b): world-space rotation deltas [..., 3, 3]. Apply R_a to the upper bone's global
    rotation (about a); its children follow; then apply R_b to the lower bone's global rotation
    (about the new b): G_a' = R_a @ G_a, G_b' = R_b @ R_a @ G_b. Then c lands on `target` when it is
    reachable (|lab - lcb| <= |target - a| <= lab + lcb); otherwise the chain points straight at it
    (fully stretched) or folds as far as it can. Bone lengths are preserved exactly (rotations only).

    The middle joint ends in the half-plane spanned by the a->target line and the bend direction:
    `pole` [..., 3] (a world direction the knee/elbow should point to, e.g. the character's forward
    for knees) when given, else the current bend direction (b's offset from the a-c line), so knees
    keep bending the way they did. Degenerate bend directions (pole parallel to a->target, or a
    straight chain without pole) fall back to the current bend, then to an arbitrary perpendicular.

    Numerics: the knee's height above the a-target line comes from Heron's formula in Kahan's
    stable form, the rotations from atan2 of cross/dot products (no acos), so targets near full
    extension are reached to float precision.
    """
    lab = (b - a).norm(dim=-1, keepdim=True)
    lcb = (c - b).norm(dim=-1, keepdim=True)
    to_t = target - a
    dist = to_t.norm(dim=-1, keepdim=True)
    # direction to the target; for a target on top of a, keep the current a->c direction
    tiny = 16 * torch.finfo(a.dtype).eps * (lab + lcb)  # below this, the target sits on a
    cur = torch.where((c - a).norm(dim=-1, keepdim=True) > tiny, c - a, b - a)
    d = torch.where(dist > tiny, to_t / dist.clamp(min=torch.finfo(a.dtype).tiny), F.normalize(cur, dim=-1))
    L = torch.minimum(torch.maximum(dist, (lab - lcb).abs()), lab + lcb)  # reachable distance

    # triangle (lab, lcb, L): height h of the knee above the a-target line (Kahan's Heron formula)
    s3 = torch.sort(torch.cat([lab, lcb, L], dim=-1), dim=-1, descending=True).values
    x, y, z = s3[..., 0:1], s3[..., 1:2], s3[..., 2:3]
    q = (x + (y + z)) * (z - (x - y)) * (z + (x - y)) * (x + (y - z))
    area = 0.25 * torch.sqrt(q.clamp(min=0.0))
    h = 2.0 * area / L.clamp(min=eps)
    along = (lab**2 + L**2 - lcb**2) / (2.0 * L.clamp(min=eps))

    # bend direction: pole, else the current bend, else any perpendicular
    p_cur, n_cur = _perp_unit(b - a, d, eps)
    if pole is not None:
        p_pole, n_pole = _perp_unit(pole.to(a.dtype), d, eps)
        p_cur = torch.where(n_pole > eps * (1 + pole.norm(dim=-1, keepdim=True)), p_pole, p_cur)
        n_cur = torch.maximum(n_cur, n_pole)
    p_dir = torch.where(n_cur > eps * (1 + lab), p_cur, _any_perp(d))

    b_goal = a + along * d + h * p_dir
    c_goal = a + L * d
    r_a = rotation_between(b - a, b_goal - a)
    b_new = a + (r_a @ (b - a)[..., None])[..., 0]
    lower = (r_a @ (c - b)[..., None])[..., 0]
    r_b = rotation_between(lower, c_goal - b_new)
    return r_a, r_b


def fk_numpy(local_rot, root_pos, offsets, parents: Sequence[int]):
    """`forward_kinematics` for numpy callers, in float64: copies inputs (read-only arrays are fine)
    and returns numpy (global_rot [..., J, 3, 3], positions [..., J, 3])."""
    import numpy as np

    g, p = forward_kinematics(torch.tensor(np.asarray(local_rot), dtype=torch.float64),
                              torch.tensor(np.asarray(root_pos), dtype=torch.float64),
                              torch.tensor(np.asarray(offsets), dtype=torch.float64), list(parents))
    return g.numpy(), p.numpy()


def global_to_local_numpy(global_rot, parents: Sequence[int]):
    """`global_to_local` for numpy callers, float64 in and out."""
    import numpy as np

    return global_to_local(torch.tensor(np.asarray(global_rot), dtype=torch.float64), list(parents)).numpy()
