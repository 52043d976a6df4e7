"""Forward kinematics and analytic two-bone IK, batched over any leading dims, in torch.

Conventions: joints are topologically ordered (parents[j] < j, parents[0] == -1);
global_rot[j] = global_rot[parent] @ local_rot[j];
pos[j] = pos[parent] + global_rot[parent] @ offset[j]; the root position is given directly (cm).
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F

from flowcore.rotations import axis_angle_to_matrix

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


def two_bone_ik(
    a: Tensor, b: Tensor, c: Tensor, target: Tensor, pole: Tensor | None = None, eps: float = 1e-6
) -> tuple[Tensor, Tensor]:
    """Analytic two-bone IK (hip a -> knee b -> ankle c), all [..., 3] world positions (cm).

    Returns (R_a, R_b): world-space rotation deltas [..., 3, 3] to apply to the upper bone (about a)
    and, after it, to the lower bone (about the new b) so that c reaches `target` when reachable
    (otherwise the chain points straight at it). Bone lengths are preserved exactly. `pole` is a
    direction that keeps the bend plane (default: the current bend plane), so knees keep bending
    the way they did.
    """
    lab = (b - a).norm(dim=-1, keepdim=True)
    lcb = (c - b).norm(dim=-1, keepdim=True)
    lat = (target - a).norm(dim=-1, keepdim=True).clamp(min=eps)
    lat = torch.minimum(lat, (lab + lcb) * (1 - 1e-5))
    lat = torch.maximum(lat, (lab - lcb).abs() * (1 + 1e-5) + eps)

    def _angle(u: Tensor, v: Tensor) -> Tensor:
        return torch.acos(((F.normalize(u, dim=-1)) * F.normalize(v, dim=-1)).sum(-1, keepdim=True).clamp(-1, 1))

    # current interior angles
    ac_ab_0 = _angle(c - a, b - a)
    ba_bc_0 = _angle(a - b, c - b)
    # desired interior angles from the law of cosines
    ac_ab_1 = torch.acos(((lcb**2 - lab**2 - lat**2) / (-2 * lab * lat)).clamp(-1, 1))
    ba_bc_1 = torch.acos(((lat**2 - lab**2 - lcb**2) / (-2 * lab * lcb)).clamp(-1, 1))

    # bend axis: normal of the current chain plane, or of (a->c, pole) when a pole is given
    axis0 = torch.cross(c - a, (b - a) if pole is None else pole, dim=-1)
    axis0 = F.normalize(axis0 + eps * torch.tensor([1.0, 0.0, 0.0], dtype=a.dtype, device=a.device), dim=-1)
    r0 = axis_angle_to_matrix(axis0 * (ac_ab_1 - ac_ab_0))
    r1 = axis_angle_to_matrix(axis0 * (ba_bc_1 - ba_bc_0))
    # swing the whole chain so that a->c points at the target
    c_new = a + (r0 @ ((b - a)[..., None]))[..., 0] + (r0 @ r1 @ ((c - b)[..., None]))[..., 0]
    axis1 = torch.cross(c_new - a, target - a, dim=-1)
    s = axis1.norm(dim=-1, keepdim=True)
    ang = torch.atan2(s, ((c_new - a) * (target - a)).sum(-1, keepdim=True))
    r2 = axis_angle_to_matrix(torch.where(s > eps, axis1 / s.clamp(min=eps), torch.zeros_like(axis1)) * ang)
    return r2 @ r0, r2 @ r0 @ r1 @ (r2 @ r0).transpose(-1, -2)
