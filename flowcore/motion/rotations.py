"""Batched rotation conversions in torch (CPU and CUDA), all differentiable.

Conventions (used everywhere in flowreel):
- Rotation matrices act on column vectors: `v_world = R @ v_local`. Shape [..., 3, 3].
- Quaternions are (w, x, y, z), unit norm. Shape [..., 4].
- 6D is the first two *columns* of the matrix, flattened column-major: [r00, r10, r20, r01, r11, r21];
  identity = [1, 0, 0, 0, 1, 0] (Zhou et al. 2019).
- Axis-angle is axis * angle (radians). Shape [..., 3].
- Euler angles are radians, `angles[..., i]` about axis `order[i]`, composed as
  R = R_{order[0]} @ R_{order[1]} @ R_{order[2]} (intrinsic rotations, the BVH channel convention:
  "Zrotation Xrotation Yrotation" is order "ZXY").
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

Tensor = torch.Tensor

_AXES = {"X": 0, "Y": 1, "Z": 2}


def _axis_matrix(axis: str, angle: Tensor) -> Tensor:
    """Elementary rotation about one axis. angle [...] -> [..., 3, 3]."""
    c, s = torch.cos(angle), torch.sin(angle)
    one, zero = torch.ones_like(angle), torch.zeros_like(angle)
    if axis == "X":
        rows = (one, zero, zero, zero, c, -s, zero, s, c)
    elif axis == "Y":
        rows = (c, zero, s, zero, one, zero, -s, zero, c)
    elif axis == "Z":
        rows = (c, -s, zero, s, c, zero, zero, zero, one)
    else:
        raise ValueError(f"unknown axis {axis!r}; expected X, Y or Z")
    return torch.stack(rows, dim=-1).reshape(*angle.shape, 3, 3)


def _check_order(order: str) -> str:
    order = order.upper()
    if len(order) != 3 or any(a not in _AXES for a in order) or order[0] == order[1] or order[1] == order[2]:
        raise ValueError(f"invalid Euler order {order!r}; expected three axes like 'ZXY' or 'XYX'")
    return order


def euler_to_matrix(angles: Tensor, order: str) -> Tensor:
    """Euler angles [..., 3] (radians) in `order` -> [..., 3, 3]."""
    order = _check_order(order)
    m = _axis_matrix(order[0], angles[..., 0])
    m = m @ _axis_matrix(order[1], angles[..., 1])
    return m @ _axis_matrix(order[2], angles[..., 2])


def matrix_to_euler(m: Tensor, order: str) -> Tensor:
    """[..., 3, 3] -> Euler angles [..., 3] (radians) such that euler_to_matrix(result, order) == m.

    Handles Tait-Bryan (three distinct axes; middle angle in [-pi/2, pi/2]) and proper Euler orders
    (first == last axis; middle angle in [0, pi]); the other two angles are in (-pi, pi]. These are
    scipy's ranges. At gimbal lock the third angle is set to zero.

    Numerics (Shoemake / Day, "Euler angle extraction"): the third angle c comes from row i of m,
    then the first angle a from a column of m @ R_k(c)^T that is well conditioned for every b, so
    the angles reproduce m to machine precision even next to gimbal lock (float32 and float64).
    No data-dependent Python branches: works on any device, including 'meta'.
    """
    order = _check_order(order)
    i, j = _AXES[order[0]], _AXES[order[1]]
    k = 3 - i - j  # the axis not in {i, j}
    # Parity of the permutation (i, j, k): +1 for cyclic (XYZ, YZX, ZXY), -1 otherwise.
    sign = 1.0 if (j - i) % 3 == 1 else -1.0
    eps = torch.finfo(m.dtype).eps if m.dtype.is_floating_point else 1e-12
    if order[0] != order[2]:
        # Tait-Bryan R = Ri(a) Rj(b) Rk(c): row i = (cos b cos c, -sign cos b sin c, sign sin b)
        cb = torch.hypot(m[..., i, i], m[..., i, j])
        b = torch.atan2(sign * m[..., i, k], cb)
        c = torch.atan2(-sign * m[..., i, j], m[..., i, i])
        lock = cb < 8 * eps
    else:
        # proper Euler R = Ri(a) Rj(b) Ri(c): row i = (cos b, sin b sin c, sign sin b cos c) at (i, j, k)
        sb = torch.hypot(m[..., i, j], m[..., i, k])
        b = torch.atan2(sb, m[..., i, i])
        c = torch.atan2(m[..., i, j], sign * m[..., i, k])
        lock = sb < 8 * eps
    c = torch.where(lock, torch.zeros_like(c), c)
    # m @ R_last(c)^T = Ri(a) Rj(b), whose column j is Ri(a) e_j = (.., cos a at j, sign * sin a at k)
    m2 = m @ _axis_matrix(order[2], c).transpose(-1, -2)
    a = torch.atan2(sign * m2[..., k, j], m2[..., j, j])
    return torch.stack([a, b, c], dim=-1)


def quat_to_matrix(q: Tensor) -> Tensor:
    """Quaternions (w, x, y, z) [..., 4] -> [..., 3, 3]. Normalises first."""
    q = F.normalize(q, dim=-1)
    w, x, y, z = q.unbind(-1)
    rows = (
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    )
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


def matrix_to_quat(m: Tensor) -> Tensor:
    """[..., 3, 3] -> unit quaternions (w, x, y, z) [..., 4] with w >= 0.

    Uses the numerically stable branch per element (largest diagonal term), as in pytorch3d.
    """
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    # 4 * |component|^2 for w, x, y, z
    q_abs = torch.sqrt(torch.clamp(torch.stack([
        1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22,
    ], dim=-1), min=0.0))
    cands = torch.stack([
        torch.stack([q_abs[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01], dim=-1),
        torch.stack([m21 - m12, q_abs[..., 1] ** 2, m10 + m01, m02 + m20], dim=-1),
        torch.stack([m02 - m20, m10 + m01, q_abs[..., 2] ** 2, m12 + m21], dim=-1),
        torch.stack([m10 - m01, m20 + m02, m21 + m12, q_abs[..., 3] ** 2], dim=-1),
    ], dim=-2)  # [..., 4, 4]
    cands = cands / (2.0 * q_abs[..., :, None].clamp(min=0.1))
    best = q_abs.argmax(dim=-1)
    q = torch.gather(cands, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = F.normalize(q, dim=-1)
    return torch.where(q[..., :1] < 0, -q, q)


def matrix_to_rot6d(m: Tensor) -> Tensor:
    """[..., 3, 3] -> first two columns [..., 6] = [r00, r10, r20, r01, r11, r21]."""
    return torch.cat([m[..., :, 0], m[..., :, 1]], dim=-1)


def rot6d_to_matrix(r: Tensor) -> Tensor:
    """[..., 6] -> [..., 3, 3] by Gram-Schmidt (works for unnormalised network outputs)."""
    a1, a2 = r[..., 0:3], r[..., 3:6]
    b1 = F.normalize(a1, dim=-1)
    b2 = F.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def axis_angle_to_matrix(aa: Tensor) -> Tensor:
    """Axis-angle [..., 3] -> [..., 3, 3] (Rodrigues; exact near zero via Taylor terms)."""
    theta2 = (aa * aa).sum(-1, keepdim=True)
    theta = torch.sqrt(theta2.clamp(min=1e-24))
    small = theta2 < 1e-8
    # sin(t)/t and (1-cos(t))/t^2 with series fallbacks
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2.clamp(min=1e-24))
    x, y, z = aa.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(*aa.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=aa.dtype, device=aa.device).expand(k.shape)
    return eye + a[..., None] * k + b[..., None] * (k @ k)


def quat_to_axis_angle(q: Tensor) -> Tensor:
    """(w, x, y, z) [..., 4] -> axis-angle [..., 3], angle in [0, pi]."""
    q = F.normalize(q, dim=-1)
    q = torch.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    s = v.norm(dim=-1, keepdim=True)
    angle = 2 * torch.atan2(s, q[..., :1])
    scale = torch.where(s < 1e-8, 2.0 / q[..., :1].clamp(min=1e-8), angle / s.clamp(min=1e-12))
    return v * scale


def matrix_to_axis_angle(m: Tensor) -> Tensor:
    """[..., 3, 3] -> axis-angle [..., 3]."""
    return quat_to_axis_angle(matrix_to_quat(m))


def axis_angle_to_quat(aa: Tensor) -> Tensor:
    """Axis-angle [..., 3] -> (w, x, y, z) [..., 4]."""
    angle = aa.norm(dim=-1, keepdim=True)
    half = angle / 2
    small = angle < 1e-8
    s = torch.where(small, 0.5 - angle * angle / 48, torch.sin(half) / angle.clamp(min=1e-12))
    return torch.cat([torch.cos(half), aa * s], dim=-1)


def quat_multiply(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product a * b of (w, x, y, z) quaternions (rotation b, then a)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], dim=-1)


def rotation_between(a: Tensor, b: Tensor) -> Tensor:
    """Smallest rotation matrix taking direction a [..., 3] onto direction b [..., 3].

    Used to build canonical T-poses (align a bone with 'up', 'left', ...). Antiparallel
    inputs rotate by pi about an axis perpendicular to a.
    """
    a = F.normalize(a, dim=-1)
    b = F.normalize(b, dim=-1)
    axis = torch.cross(a, b, dim=-1)
    c = (a * b).sum(-1, keepdim=True)
    angle = torch.atan2(axis.norm(dim=-1, keepdim=True), c)
    # Near-antiparallel inputs: the tiny cross product's direction is rounding noise and need not be
    # perpendicular to a; project it onto the plane normal to a, and below a dtype-relative threshold
    # use a fixed perpendicular of a (any one rotates a by pi onto -a).
    axis = axis - (axis * a).sum(-1, keepdim=True) * a
    s = axis.norm(dim=-1, keepdim=True)
    helper = torch.where(a[..., :1].abs() < 0.9, torch.tensor([1.0, 0, 0], dtype=a.dtype, device=a.device),
                         torch.tensor([0, 1.0, 0], dtype=a.dtype, device=a.device))
    perp = F.normalize(torch.cross(a, helper, dim=-1), dim=-1)
    tiny = 64 * torch.finfo(a.dtype).eps
    unit = torch.where(s > tiny, axis / s.clamp(min=tiny), perp)
    return axis_angle_to_matrix(unit * angle)
