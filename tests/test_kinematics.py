"""Forward kinematics against an independent numpy reference (4x4 homogeneous transforms, written
here), global_to_local, and the analytic two-bone IK (reach, bone lengths, bend plane / pole,
unreachable targets, precision near the reach limits, float32, 'meta' device)."""

from __future__ import annotations


import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from flowcore.motion.kinematics import forward_kinematics, global_to_local, two_bone_ik

torch.set_num_threads(1)
SETTINGS = settings(max_examples=40, deadline=3000, suppress_health_check=[HealthCheck.too_slow])


# ---------------------------------------------------------------------------------- FK
def _reference_fk(local_rot: np.ndarray, root_pos: np.ndarray, offsets: np.ndarray, parents: list[int]) -> np.ndarray:
    """Independent FK: chain 4x4 transforms per joint, one frame at a time. -> positions [N, J, 3]."""
    N, J = local_rot.shape[:2]
    out = np.zeros((N, J, 3))
    for n in range(N):
        world: list[np.ndarray] = []
        for j in range(J):
            t = np.eye(4)
            t[:3, :3] = local_rot[n, j]
            t[:3, 3] = root_pos[n] if parents[j] < 0 else offsets[n, j]
            world.append(t if parents[j] < 0 else world[parents[j]] @ t)
            out[n, j] = world[j][:3, 3]
    return out


@st.composite
def skeletons(draw) -> tuple[list[int], np.ndarray, np.ndarray, np.ndarray]:
    J = draw(st.integers(1, 12))
    parents = [-1] + [draw(st.integers(0, j - 1)) for j in range(1, J)]
    N = draw(st.integers(1, 4))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    rot = Rotation.random(N * J, random_state=rng).as_matrix().reshape(N, J, 3, 3)
    offsets = rng.normal(scale=20.0, size=(N, J, 3))
    root = rng.normal(scale=100.0, size=(N, 3))
    return parents, rot, offsets, root


@SETTINGS
@given(skel=skeletons(), per_frame_offsets=st.booleans())
def test_fk_matches_numpy_reference(skel, per_frame_offsets: bool) -> None:
    parents, rot, offsets, root = skel
    if not per_frame_offsets:
        offsets = np.broadcast_to(offsets[:1], offsets.shape).copy()
    ref = _reference_fk(rot, root, offsets, parents)
    off_t = torch.from_numpy(offsets if per_frame_offsets else offsets[0])
    g, pos = forward_kinematics(torch.from_numpy(rot), torch.from_numpy(root), off_t, parents)
    np.testing.assert_allclose(pos.numpy(), ref, atol=1e-9)
    # global rotations: product along the chain; global_to_local inverts it
    np.testing.assert_allclose(global_to_local(g, parents).numpy(), rot, atol=1e-12)
    # float32: same result to float32 precision (coordinates up to a few hundred cm)
    g32, pos32 = forward_kinematics(torch.from_numpy(rot).float(), torch.from_numpy(root).float(), off_t.float(), parents)
    assert pos32.dtype == torch.float32
    assert np.abs(pos32.double().numpy() - ref).max() < 1e-3


def test_fk_leading_batch_dims_and_meta_device() -> None:
    parents = [-1, 0, 1, 1, 0]
    rot = torch.from_numpy(Rotation.random(2 * 3 * 5, random_state=0).as_matrix().reshape(2, 3, 5, 3, 3))
    root = torch.randn(2, 3, 3, dtype=torch.float64)
    off = torch.randn(5, 3, dtype=torch.float64)
    g, p = forward_kinematics(rot, root, off, parents)
    assert g.shape == (2, 3, 5, 3, 3) and p.shape == (2, 3, 5, 3)
    ref = _reference_fk(rot.reshape(6, 5, 3, 3).numpy(), root.reshape(6, 3).numpy(),
                        np.broadcast_to(off.numpy(), (6, 5, 3)), parents)
    np.testing.assert_allclose(p.reshape(6, 5, 3).numpy(), ref, atol=1e-9)
    gm, pm = forward_kinematics(torch.empty(4, 9, 5, 3, 3, device="meta"), torch.empty(4, 9, 3, device="meta"),
                                torch.empty(5, 3, device="meta"), parents)
    assert gm.shape == (4, 9, 5, 3, 3) and pm.shape == (4, 9, 5, 3) and pm.device.type == "meta"
    assert global_to_local(gm, parents).shape == gm.shape


def test_fk_rejects_unordered_parents() -> None:
    with pytest.raises(ValueError, match="topologically"):
        forward_kinematics(torch.eye(3).expand(3, 3, 3), torch.zeros(3), torch.zeros(3, 3), [-1, 2, 0])


# ---------------------------------------------------------------------------------- two-bone IK
unit3 = arrays(np.float64, (8, 3), elements=st.floats(-1, 1, width=64)).filter(
    lambda v: bool((np.linalg.norm(v, axis=1) > 0.2).all()))


def _apply(a, b, c, ra, rb):
    """Positions after applying the IK deltas as documented: G_a' = R_a G_a, G_b' = R_b R_a G_b."""
    b2 = a + (ra @ (b - a)[..., None])[..., 0]
    c2 = b2 + (rb @ ra @ (c - b)[..., None])[..., 0]
    return b2, c2


@st.composite
def chains(draw):
    u, v, w = draw(unit3), draw(unit3), draw(unit3)
    lengths = draw(arrays(np.float64, (8, 2), elements=st.floats(5.0, 60.0, width=64)))
    frac = draw(arrays(np.float64, (8,), elements=st.floats(0.0, 1.0, width=64)))
    a = draw(arrays(np.float64, (8, 3), elements=st.floats(-100, 100, width=64)))
    lab, lcb = lengths[:, :1], lengths[:, 1:]
    b = a + lab * u / np.linalg.norm(u, axis=1, keepdims=True)
    c = b + lcb * v / np.linalg.norm(v, axis=1, keepdims=True)
    lo, hi = np.abs(lab - lcb), lab + lcb
    r = lo + frac[:, None] * (hi - lo)
    t = a + r * w / np.linalg.norm(w, axis=1, keepdims=True)
    return a, b, c, t, lab, lcb


@SETTINGS
@given(ch=chains(), use_pole=st.booleans(), pole=unit3)
def test_two_bone_ik_reaches_reachable_targets(ch, use_pole: bool, pole: np.ndarray) -> None:
    a, b, c, t, lab, lcb = (torch.from_numpy(x) for x in ch)
    p = torch.from_numpy(pole) if use_pole else None
    ra, rb = two_bone_ik(a, b, c, t, p)
    for r in (ra, rb):  # proper rotations
        np.testing.assert_allclose((r @ r.transpose(-1, -2)).numpy(), np.broadcast_to(np.eye(3), r.shape), atol=1e-12)
        np.testing.assert_allclose(torch.linalg.det(r).numpy(), 1.0, atol=1e-12)
    b2, c2 = _apply(a, b, c, ra, rb)
    assert (c2 - t).norm(dim=-1).max().item() < 1e-8  # cm, coordinates up to ~200 cm
    np.testing.assert_allclose((b2 - a).norm(dim=-1, keepdim=True).numpy(), lab.numpy(), atol=1e-10)
    np.testing.assert_allclose((c2 - b2).norm(dim=-1, keepdim=True).numpy(), lcb.numpy(), atol=1e-10)
    if p is not None:
        # the knee lies in the plane (a, a->t, pole), on the pole's side of the a->t line
        d = F.normalize(t - a, dim=-1)
        p_perp = p - (p * d).sum(-1, keepdim=True) * d
        ok = (p_perp.norm(dim=-1) > 1e-3) & ((t - a).norm(dim=-1) > 1e-6)
        n = F.normalize(torch.cross(d, p_perp, dim=-1), dim=-1)
        if ok.any():
            assert ((b2 - a) * n).sum(-1)[ok].abs().max().item() < 1e-8
            assert (((b2 - a) * p_perp).sum(-1)[ok] >= -1e-8).all()


@SETTINGS
@given(ch=chains())
def test_two_bone_ik_default_keeps_bend_side(ch) -> None:
    """Without a pole the knee stays on the side of the a->target line where it was."""
    a, b, c, t, lab, lcb = (torch.from_numpy(x) for x in ch)
    ra, rb = two_bone_ik(a, b, c, t)
    b2, _ = _apply(a, b, c, ra, rb)
    d = F.normalize(t - a, dim=-1)
    before = (b - a) - ((b - a) * d).sum(-1, keepdim=True) * d
    after = (b2 - a) - ((b2 - a) * d).sum(-1, keepdim=True) * d
    ok = (before.norm(dim=-1) > 1e-3) & (after.norm(dim=-1) > 1e-3) & ((t - a).norm(dim=-1) > 1e-6)
    cosang = (F.normalize(before, dim=-1) * F.normalize(after, dim=-1)).sum(-1)
    assert (cosang[ok] > 1 - 1e-9).all()


def test_two_bone_ik_near_reach_limits() -> None:
    """Targets at (1 - 10^-k) of full extension and just above the fold limit are hit to ~1e-9 cm
    (float64) and ~1e-4 cm (float32). (The former acos/clamp version missed by up to 1e-3 cm.)"""
    rng = np.random.default_rng(3)
    n = 400
    a = rng.normal(scale=20, size=(n, 3))
    u, v, w = (rng.normal(size=(n, 3)) for _ in range(3))
    lab, lcb = rng.uniform(20, 50, (n, 1)), rng.uniform(20, 50, (n, 1))
    b = a + lab * u / np.linalg.norm(u, axis=1, keepdims=True)
    c = b + lcb * v / np.linalg.norm(v, axis=1, keepdims=True)
    k = np.repeat(np.arange(1, 11), n // 10)[:, None]
    r = np.where(np.arange(n)[:, None] % 2 == 0, (lab + lcb) * (1 - 10.0 ** -k), np.abs(lab - lcb) * (1 + 10.0 ** -k) + 1e-9)
    t = a + r * w / np.linalg.norm(w, axis=1, keepdims=True)
    for dt, tol in [(torch.float64, 1e-9), (torch.float32, 3e-4)]:
        A, B, C, Tt = (torch.from_numpy(x).to(dt) for x in (a, b, c, t))
        ra, rb = two_bone_ik(A, B, C, Tt)
        b2, c2 = _apply(A, B, C, ra, rb)
        assert ra.dtype == dt
        assert (c2 - Tt).norm(dim=-1).max().item() < tol
        assert ((c2 - b2).norm(dim=-1, keepdim=True) - torch.from_numpy(lcb).to(dt)).abs().max().item() < tol


def test_two_bone_ik_unreachable_targets_stretch_or_fold_toward_target() -> None:
    a = torch.zeros(2, 3, dtype=torch.float64)
    b = torch.tensor([[0.0, -40.0, 5.0]] * 2, dtype=torch.float64)
    c = torch.tensor([[0.0, -70.0, 0.0]] * 2, dtype=torch.float64)  # lab 40.3, lcb 30.4
    lab, lcb = (b - a).norm(dim=-1), (c - b).norm(dim=-1)
    t = torch.tensor([[30.0, -200.0, 10.0], [1.0, -0.5, 0.2]], dtype=torch.float64)  # too far, too close
    ra, rb = two_bone_ik(a, b, c, t)
    b2, c2 = _apply(a, b, c, ra, rb)
    d = F.normalize(t - a, dim=-1)
    # far target: fully stretched along a->t
    np.testing.assert_allclose(c2[0].numpy(), (d[0] * (lab[0] + lcb[0])).numpy(), atol=1e-9)
    np.testing.assert_allclose(F.normalize(b2[0] - a[0], dim=-1).numpy(), d[0].numpy(), atol=1e-9)
    # near target: folded, ankle as close as it can get (|lab - lcb| from a) in the target direction
    np.testing.assert_allclose(c2[1].numpy(), (d[1] * (lab[1] - lcb[1]).abs()).numpy(), atol=1e-9)
    np.testing.assert_allclose((b2 - a).norm(dim=-1).numpy(), lab.numpy(), atol=1e-12)
    np.testing.assert_allclose((c2 - b2).norm(dim=-1).numpy(), lcb.numpy(), atol=1e-12)


def test_two_bone_ik_through_fk_on_a_leg() -> None:
    """Turn the world deltas into local rotations of a hip-knee-ankle chain and run FK: ankle on target."""
    parents = [-1, 0, 1, 2]  # pelvis, hip, knee, ankle
    offsets = torch.tensor([[0, 0, 0], [10, -5, 0], [0, -42, 1], [0, -40, -2]], dtype=torch.float64)
    T = 16
    local = torch.from_numpy(Rotation.from_rotvec(0.4 * Rotation.random(T * 4, random_state=5).as_rotvec())
                             .as_matrix().reshape(T, 4, 3, 3))
    root = torch.randn(T, 3, dtype=torch.float64) * 5 + torch.tensor([0.0, 90.0, 0.0], dtype=torch.float64)
    g, p = forward_kinematics(local, root, offsets, parents)
    target = p[:, 3] + torch.randn(T, 3, dtype=torch.float64) * 6
    target = p[:, 1] + F.normalize(target - p[:, 1], dim=-1) * (target - p[:, 1]).norm(dim=-1, keepdim=True).clamp(max=75)
    pole = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand(T, 3)  # knees forward
    ra, rb = two_bone_ik(p[:, 1], p[:, 2], p[:, 3], target, pole)
    g_hip = ra @ g[:, 1]
    g_knee = rb @ ra @ g[:, 2]
    new_local = local.clone()
    new_local[:, 1] = g[:, 0].transpose(-1, -2) @ g_hip
    new_local[:, 2] = g_hip.transpose(-1, -2) @ g_knee
    new_local[:, 3] = g_knee.transpose(-1, -2) @ g[:, 3]  # keep the foot's world orientation
    g2, p2 = forward_kinematics(new_local, root, offsets, parents)
    assert (p2[:, 3] - target).norm(dim=-1).max().item() < 1e-9
    np.testing.assert_allclose(g2[:, 3].numpy(), g[:, 3].numpy(), atol=1e-12)
    np.testing.assert_allclose(p2[:, :2].numpy(), p[:, :2].numpy(), atol=1e-12)  # pelvis and hip unmoved


def test_two_bone_ik_float32_and_meta_device() -> None:
    a = torch.zeros(5, 3)
    b = torch.tensor([0.0, -40.0, 3.0]).expand(5, 3)
    c = torch.tensor([0.0, -80.0, 0.0]).expand(5, 3)
    t = torch.tensor([[5.0, -70.0, 10.0]]).expand(5, 3)
    ra, rb = two_bone_ik(a, b, c, t)
    assert ra.dtype == torch.float32
    assert (_apply(a, b, c, ra, rb)[1] - t).norm(dim=-1).max().item() < 1e-4
    m = [torch.empty(2, 7, 3, device="meta") for _ in range(5)]
    ra, rb = two_bone_ik(*m[:4], pole=m[4])
    assert ra.shape == rb.shape == (2, 7, 3, 3) and ra.device.type == "meta"
    ra, rb = two_bone_ik(*m[:4])
    assert ra.shape == (2, 7, 3, 3)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
def test_cuda_matches_cpu() -> None:
    """Rotations, FK and IK give the CPU results on CUDA (float32)."""
    from flowcore.motion import rotations as R

    parents = [-1, 0, 1, 2, 0, 4]
    rot = torch.from_numpy(Rotation.random(32 * 6, random_state=7).as_matrix().reshape(32, 6, 3, 3)).float()
    root = torch.randn(32, 3)
    off = torch.randn(6, 3) * 20
    outs = {}
    for dev in ("cpu", "cuda"):
        r, rp, o = rot.to(dev), root.to(dev), off.to(dev)
        g, p = forward_kinematics(r, rp, o, parents)
        e = R.matrix_to_euler(r, "ZXY")
        q = R.matrix_to_quat(r)
        ra, rb = two_bone_ik(p[:, 1], p[:, 2], p[:, 3], p[:, 3] + 1.0)
        outs[dev] = [x.cpu() for x in (g, p, e, q, ra, rb)]
    for a, b in zip(outs["cpu"], outs["cuda"]):
        assert (a - b).abs().max().item() < 1e-3
