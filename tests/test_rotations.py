"""Property tests for flowcore.motion.rotations against scipy.spatial.transform.Rotation (an independent
implementation) and against each other (round trips), in float64 and float32, incl. gimbal lock.

scipy conventions used as the reference: upper-case Euler sequences are intrinsic, so scipy "ZXY" ==
R = Rz @ Rx @ Ry == BVH channels "Zrotation Xrotation Yrotation" == our order "ZXY". scipy quaternions
are scalar-last (x, y, z, w); ours are (w, x, y, z).
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from flowcore.motion import rotations as R

torch.set_num_threads(1)

TAIT_BRYAN = ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"]
PROPER = ["XYX", "XZX", "YXY", "YZY", "ZXZ", "ZYZ"]
ORDERS = TAIT_BRYAN + PROPER
DTYPES = [torch.float64, torch.float32]
TOL = {torch.float64: 1e-10, torch.float32: 2e-5}

SETTINGS = settings(max_examples=40, deadline=2000, suppress_health_check=[HealthCheck.too_slow])

finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False, width=64)
quat_batches = arrays(np.float64, st.tuples(st.integers(1, 16), st.just(4)), elements=finite).filter(
    lambda q: bool((np.linalg.norm(q, axis=-1) > 0.1).all()))
angle = st.floats(-math.pi, math.pi, allow_nan=False, width=64)
angle_batches = arrays(np.float64, st.tuples(st.integers(1, 16), st.just(3)), elements=angle)


def _t(x: np.ndarray, dtype: torch.dtype) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(x)).to(dtype)


def _sp_from_wxyz(q: np.ndarray) -> Rotation:
    return Rotation.from_quat(np.concatenate([q[..., 1:], q[..., :1]], axis=-1))


def _mats(q: np.ndarray) -> np.ndarray:
    return _sp_from_wxyz(q).as_matrix()


def _close(a: torch.Tensor, b: np.ndarray | torch.Tensor, tol: float) -> None:
    b = b if isinstance(b, torch.Tensor) else torch.from_numpy(np.asarray(b))
    err = (a.double() - b.double()).abs().max().item()
    assert err <= tol, f"max abs error {err:.3e} > {tol:.1e}"


def _lock_angles(order: str, n: int, rng: np.random.Generator) -> np.ndarray:
    """Angles at and next to gimbal lock: middle angle = lock value + 0, +-1e-k."""
    ang = rng.uniform(-math.pi, math.pi, (n, 3))
    locks = [0.0, math.pi] if order[0] == order[2] else [math.pi / 2, -math.pi / 2]
    for i in range(n):
        k = i % 14
        delta = 0.0 if k == 0 else (10.0 ** -k) * (1 if i % 2 else -1)
        base = locks[(i // 14) % 2]
        ang[i, 1] = base + (abs(delta) if base == 0.0 else (-abs(delta) if base == math.pi else delta))
    return ang


# ---------------------------------------------------------------------------------- Euler
@pytest.mark.parametrize("order", ORDERS)
@SETTINGS
@given(ang=angle_batches)
def test_euler_to_matrix_matches_scipy(order: str, ang: np.ndarray) -> None:
    for dt in DTYPES:
        _close(R.euler_to_matrix(_t(ang, dt), order), Rotation.from_euler(order, ang).as_matrix(), TOL[dt])


@pytest.mark.parametrize("order", ORDERS)
@SETTINGS
@given(q=quat_batches)
def test_matrix_to_euler_round_trip_and_scipy_angles(order: str, q: np.ndarray) -> None:
    m = _mats(q)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # scipy: "Gimbal lock detected" (checked below)
        ref = Rotation.from_matrix(m).as_euler(order)
    for dt in DTYPES:
        e = R.matrix_to_euler(_t(m, dt), order)
        _close(R.euler_to_matrix(e, order), m, 4 * TOL[dt])
        # same angles as scipy (ranges: middle [-pi/2, pi/2] or [0, pi], others (-pi, pi]) away from lock
        mid = ref[:, 1]
        dist_lock = np.abs(np.cos(mid)) if order[0] != order[2] else np.abs(np.sin(mid))
        ok = dist_lock > (1e-2 if dt == torch.float32 else 1e-6)
        if ok.any():
            d = np.angle(np.exp(1j * (e.double().numpy() - ref)))[ok]
            assert np.abs(d).max() < (1e-3 if dt == torch.float32 else 1e-8)


@pytest.mark.parametrize("order", ORDERS)
def test_matrix_to_euler_gimbal_lock(order: str) -> None:
    """Exactly at and within 1e-1..1e-13 rad of gimbal lock, angles still reproduce the matrix."""
    ang = _lock_angles(order, 280, np.random.default_rng(0))
    m = Rotation.from_euler(order, ang).as_matrix()
    for dt in DTYPES:
        mt = _t(m, dt)
        e = R.matrix_to_euler(mt, order)
        assert torch.isfinite(e).all()
        _close(R.euler_to_matrix(e, order), mt, 4 * TOL[dt])
    # exact lock: third angle zero (documented convention, same as scipy)
    exact = _t(m[::14], torch.float64)
    assert R.matrix_to_euler(exact, order)[..., 2].abs().max() < 1e-12


def test_bvh_zxy_convention() -> None:
    """order 'ZXY' == Rz @ Rx @ Ry (BVH 'Zrotation Xrotation Yrotation')."""
    a = torch.tensor([0.3, -0.7, 1.1], dtype=torch.float64)
    rz = R.euler_to_matrix(torch.tensor([0.3, 0.0, 0.0], dtype=torch.float64), "ZXY")
    rx = R.euler_to_matrix(torch.tensor([0.0, -0.7, 0.0], dtype=torch.float64), "ZXY")
    ry = R.euler_to_matrix(torch.tensor([0.0, 0.0, 1.1], dtype=torch.float64), "ZXY")
    _close(R.euler_to_matrix(a, "ZXY"), rz @ rx @ ry, 1e-14)
    assert abs(rz[0, 1].item() + math.sin(0.3)) < 1e-14  # Rz acts on column vectors: x -> (cos, sin)


@pytest.mark.parametrize("bad", ["ZZY", "XY", "ABC", "XYZX"])
def test_invalid_order(bad: str) -> None:
    with pytest.raises(ValueError):
        R.euler_to_matrix(torch.zeros(3), bad)


# ---------------------------------------------------------------------------------- quaternions
@SETTINGS
@given(q=quat_batches)
def test_quat_to_matrix_matches_scipy(q: np.ndarray) -> None:
    for dt in DTYPES:
        _close(R.quat_to_matrix(_t(q, dt)), _mats(q), TOL[dt])  # unnormalised input is normalised


@SETTINGS
@given(q=quat_batches)
def test_matrix_to_quat_matches_scipy(q: np.ndarray) -> None:
    m = _mats(q)
    ref = Rotation.from_matrix(m).as_quat()  # x y z w
    ref = np.concatenate([ref[:, 3:], ref[:, :3]], axis=1)
    ref = np.where(ref[:, :1] < 0, -ref, ref)
    for dt in DTYPES:
        out = R.matrix_to_quat(_t(m, dt))
        assert (out[..., 0] >= 0).all()
        _close(out.norm(dim=-1), np.ones(len(q)), TOL[dt])
        # sign is ambiguous only at w == 0: compare up to sign there
        err = torch.minimum((out.double() - _t(ref, torch.float64)).abs().amax(-1),
                            (out.double() + _t(ref, torch.float64)).abs().amax(-1))
        assert err.max().item() < 10 * TOL[dt]
        _close(R.quat_to_matrix(out), m, 4 * TOL[dt])


def test_matrix_to_quat_180_degree_rotations() -> None:
    """w = 0 exactly (rotations by pi): the non-w branches of the stable conversion."""
    axes = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -1, 1], [0, 1, -1]], dtype=np.float64)
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    m = Rotation.from_rotvec(axes * math.pi).as_matrix()
    for dt in DTYPES:
        _close(R.quat_to_matrix(R.matrix_to_quat(_t(m, dt))), m, 4 * TOL[dt])


@SETTINGS
@given(a=quat_batches, b=quat_batches)
def test_quat_multiply_composes_like_matrices(a: np.ndarray, b: np.ndarray) -> None:
    n = min(len(a), len(b))
    a, b = a[:n], b[:n]
    ref = (_sp_from_wxyz(a) * _sp_from_wxyz(b)).as_matrix()  # apply b, then a
    for dt in DTYPES:
        _close(R.quat_to_matrix(R.quat_multiply(_t(a, dt), _t(b, dt))), ref, TOL[dt] * 10)


# ---------------------------------------------------------------------------------- 6D
@SETTINGS
@given(q=quat_batches)
def test_rot6d_round_trip(q: np.ndarray) -> None:
    m = _mats(q)
    for dt in DTYPES:
        r6 = R.matrix_to_rot6d(_t(m, dt))
        _close(r6, np.concatenate([m[:, :, 0], m[:, :, 1]], axis=-1), 0.0 if dt == torch.float64 else 1e-7)
        _close(R.rot6d_to_matrix(r6), m, 4 * TOL[dt])


@SETTINGS
@given(x=arrays(np.float64, st.tuples(st.integers(1, 16), st.just(6)), elements=st.floats(-10, 10, width=64)))
def test_rot6d_to_matrix_is_a_rotation_for_any_input(x: np.ndarray) -> None:
    a1, a2 = x[:, :3], x[:, 3:]
    n1 = np.linalg.norm(a1, axis=1)
    perp = a2 - (a2 * a1).sum(1, keepdims=True) * a1 / np.maximum(n1, 1e-6)[:, None] ** 2
    keep = (n1 > 1e-3) & (np.linalg.norm(perp, axis=1) > 1e-3)  # non-degenerate network outputs
    if not keep.any():
        return
    m = R.rot6d_to_matrix(_t(x[keep], torch.float64)).numpy()
    np.testing.assert_allclose(m @ np.swapaxes(m, -1, -2), np.broadcast_to(np.eye(3), m.shape), atol=1e-10)
    np.testing.assert_allclose(np.linalg.det(m), 1.0, atol=1e-10)
    # first column is the normalised first input vector; second lies in span(a1, a2) (Gram-Schmidt)
    np.testing.assert_allclose(m[:, :, 0], a1[keep] / n1[keep, None], atol=1e-10)
    assert np.abs((np.cross(a1[keep], a2[keep]) * m[:, :, 1]).sum(1)).max() < 1e-6 * (
        1 + np.abs(np.cross(a1[keep], a2[keep])).max())


# ---------------------------------------------------------------------------------- axis-angle
aa_batches = arrays(np.float64, st.tuples(st.integers(1, 16), st.just(3)), elements=st.floats(-3.0, 3.0, width=64)).filter(
    lambda v: bool((np.linalg.norm(v, axis=-1) < math.pi - 1e-3).all()))


@SETTINGS
@given(aa=aa_batches)
def test_axis_angle_to_matrix_matches_scipy(aa: np.ndarray) -> None:
    for dt in DTYPES:
        _close(R.axis_angle_to_matrix(_t(aa, dt)), Rotation.from_rotvec(aa).as_matrix(), TOL[dt])


@SETTINGS
@given(aa=aa_batches)
def test_axis_angle_quat_pairs_match_scipy(aa: np.ndarray) -> None:
    ref_q = Rotation.from_rotvec(aa).as_quat()
    ref_q = np.concatenate([ref_q[:, 3:], ref_q[:, :3]], axis=1)
    for dt in DTYPES:
        q = R.axis_angle_to_quat(_t(aa, dt))
        _close(q, ref_q, TOL[dt])  # |angle| < pi -> w > 0, same sign as scipy
        _close(R.quat_to_axis_angle(q), aa, 10 * TOL[dt])
        _close(R.matrix_to_axis_angle(R.axis_angle_to_matrix(_t(aa, dt))), aa, 100 * TOL[dt])


@SETTINGS
@given(q=quat_batches)
def test_matrix_to_axis_angle_matches_scipy(q: np.ndarray) -> None:
    m = _mats(q)
    ref = Rotation.from_matrix(m).as_rotvec()
    for dt in DTYPES:
        out = R.matrix_to_axis_angle(_t(m, dt))
        assert (out.norm(dim=-1) <= math.pi + 1e-5).all()
        _close(R.axis_angle_to_matrix(out), m, 10 * TOL[dt])
        ok = np.linalg.norm(ref, axis=1) < math.pi - 1e-3  # at pi, +-axis are both right
        if ok.any():
            _close(out[torch.from_numpy(ok)], ref[ok], 1e-3 if dt == torch.float32 else 1e-8)


def test_axis_angle_small_and_zero_angles() -> None:
    """Taylor branches: exact identity at 0, correct first order at 1e-9..1e-3 rad."""
    rng = np.random.default_rng(1)
    axes = rng.normal(size=(40, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    aa = axes * np.repeat(10.0 ** -np.arange(3, 13), 4)[:, None]
    aa = np.concatenate([aa, np.zeros((1, 3))])
    for dt in DTYPES:
        t = _t(aa, dt)
        _close(R.axis_angle_to_matrix(t), Rotation.from_rotvec(aa).as_matrix(), TOL[dt])
        _close(R.quat_to_axis_angle(R.axis_angle_to_quat(t)), aa, TOL[dt])
        _close(R.matrix_to_axis_angle(R.axis_angle_to_matrix(t)), aa, 10 * TOL[dt])
    g = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    R.axis_angle_to_matrix(g).sum().backward()
    assert torch.isfinite(g.grad).all()


# ---------------------------------------------------------------------------------- rotation_between
vec_batches = arrays(np.float64, st.tuples(st.integers(1, 16), st.just(3)), elements=finite).filter(
    lambda v: bool((np.linalg.norm(v, axis=-1) > 0.1).all()))


@SETTINGS
@given(a=vec_batches, b=vec_batches)
def test_rotation_between_maps_a_onto_b_minimally(a: np.ndarray, b: np.ndarray) -> None:
    n = min(len(a), len(b))
    a, b = a[:n], b[:n]
    an = a / np.linalg.norm(a, axis=1, keepdims=True)
    bn = b / np.linalg.norm(b, axis=1, keepdims=True)
    for dt in DTYPES:
        m = R.rotation_between(_t(a, dt), _t(b, dt))
        _close((m @ _t(an, dt)[..., None])[..., 0], bn, 10 * TOL[dt])
        # minimal: rotation angle equals the angle between a and b
        ang = Rotation.from_matrix(m.double().numpy()).magnitude()
        ref = np.arctan2(np.linalg.norm(np.cross(an, bn), axis=1), (an * bn).sum(1))
        assert np.abs(ang - ref).max() < (1e-3 if dt == torch.float32 else 1e-7)


def test_rotation_between_parallel_and_antiparallel() -> None:
    v = torch.tensor([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.3, -0.2, 0.9]], dtype=torch.float64)
    _close(R.rotation_between(v, 2 * v), torch.eye(3).expand(3, 3, 3), 1e-12)
    m = R.rotation_between(v, -v)
    _close((m @ v[..., None])[..., 0], -v, 1e-12)
    _close(torch.linalg.det(m), torch.ones(3), 1e-12)


# ---------------------------------------------------------------------------------- batching / devices
def test_float32_in_float32_out_and_batched_shapes() -> None:
    q = torch.randn(2, 5, 4)
    m = R.quat_to_matrix(q)
    assert m.dtype == torch.float32 and m.shape == (2, 5, 3, 3)
    for f, shape in [
        (lambda: R.matrix_to_quat(m), (2, 5, 4)),
        (lambda: R.matrix_to_rot6d(m), (2, 5, 6)),
        (lambda: R.rot6d_to_matrix(R.matrix_to_rot6d(m)), (2, 5, 3, 3)),
        (lambda: R.matrix_to_axis_angle(m), (2, 5, 3)),
        (lambda: R.matrix_to_euler(m, "ZXY"), (2, 5, 3)),
        (lambda: R.euler_to_matrix(R.matrix_to_euler(m, "ZYZ"), "ZYZ"), (2, 5, 3, 3)),
        (lambda: R.quat_multiply(q, q), (2, 5, 4)),
        (lambda: R.rotation_between(m[..., 0], m[..., 1]), (2, 5, 3, 3)),
    ]:
        out = f()
        assert out.dtype == torch.float32 and out.shape == shape


@pytest.mark.parametrize("order", ["ZXY", "XZX"])
def test_meta_device_shapes(order: str) -> None:
    """Every function runs on the 'meta' device (no data-dependent Python branches) and keeps shapes."""
    m = torch.empty(4, 7, 3, 3, device="meta")
    q = torch.empty(4, 7, 4, device="meta")
    v = torch.empty(4, 7, 3, device="meta")
    assert R.matrix_to_euler(m, order).shape == (4, 7, 3)
    assert R.euler_to_matrix(v, order).shape == (4, 7, 3, 3)
    assert R.matrix_to_quat(m).shape == (4, 7, 4)
    assert R.quat_to_matrix(q).shape == (4, 7, 3, 3)
    assert R.matrix_to_rot6d(m).shape == (4, 7, 6)
    assert R.rot6d_to_matrix(torch.empty(4, 7, 6, device="meta")).shape == (4, 7, 3, 3)
    assert R.axis_angle_to_matrix(v).shape == (4, 7, 3, 3)
    assert R.matrix_to_axis_angle(m).shape == (4, 7, 3)
    assert R.axis_angle_to_quat(v).shape == (4, 7, 4)
    assert R.quat_to_axis_angle(q).shape == (4, 7, 3)
    assert R.quat_multiply(q, q).shape == (4, 7, 4)
    assert R.rotation_between(v, v).shape == (4, 7, 3, 3)
