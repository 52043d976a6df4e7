"""The dual feature representation: layout, canonicalisation, exact decoders, skeleton condition.

Synthetic motions come from the real default skeleton and flowcore.motion.kinematics FK; acceptance
tests run on real Bandai and Mixamo clips loaded with flowcore.motion.motion.load_motion."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from flowcore.model import features as F
from flowcore.motion.kinematics import forward_kinematics
from flowcore.motion.rotations import axis_angle_to_matrix

torch.set_num_threads(1)
J22 = 22


def _fk(m) -> np.ndarray:
    _, p = forward_kinematics(torch.tensor(np.asarray(m.local_rot), dtype=torch.float64),
                              torch.tensor(np.asarray(m.root_pos), dtype=torch.float64),
                              torch.tensor(np.asarray(m.skeleton.offsets), dtype=torch.float64), list(m.skeleton.parents))
    return p.numpy()


def _skeleton():
    from flowcore.motion.topology import default_skeleton

    return default_skeleton()


def _synthetic(T: int = 240, seed: int = 0, turn_rate: float = 0.3, speed: float = 3.0, fps: float = 30.0,
               skeleton=None, wobble: float = 0.25):
    """A walking-and-turning motion: smooth random joint rotations, yawing root, bobbing hips."""
    from flowcore.motion.motion import Motion

    sk = skeleton or _skeleton()
    rng = np.random.default_rng(seed)
    t = np.arange(T) / fps
    aa = np.zeros((T, sk.num_joints, 3))
    for k in range(3):
        amp = rng.normal(0, wobble / (k + 1), (sk.num_joints, 3))
        f = rng.uniform(0.3, 2.0, (sk.num_joints, 3))
        ph = rng.uniform(0, 2 * np.pi, (sk.num_joints, 3))
        aa += amp * np.sin(2 * np.pi * f * t[:, None, None] + ph)
    local = axis_angle_to_matrix(torch.tensor(aa)).numpy()
    heading = 0.7 + turn_rate * t + 0.4 * np.sin(0.5 * t)
    yaw = axis_angle_to_matrix(torch.tensor(np.stack([0 * t, heading, 0 * t], -1))).numpy()
    tilt = axis_angle_to_matrix(torch.tensor(rng.normal(0, 0.05, 3))).numpy()
    local[:, 0] = yaw @ tilt
    fwd = np.stack([np.sin(heading), 0 * t, np.cos(heading)], -1)
    root = np.cumsum(fwd * speed, 0) + np.array([40.0, 0.0, -25.0])
    root[:, 1] = 95 + 2 * np.sin(2 * np.pi * 1.8 * t)
    return Motion(skeleton=sk, local_rot=local, root_pos=root, fps=fps, meta={})


def _rms(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(((a - b) ** 2).sum(-1).mean()))


# ----------------------------------------------------------------------------- layout


def test_layout_partitions_the_feature_vector():
    lay = F.FeatureLayout(J22)
    assert (lay.D_gen, lay.D_ret, lay.D) == (8 + 12 * 22, 12 * 22, 8 + 24 * 22)
    covered = np.zeros(lay.D, dtype=int)
    for sl in (lay.gen_root_yaw_vel, lay.gen_root_vel_xz, lay.gen_root_y, lay.gen_rot6d, lay.gen_ric,
               lay.gen_vel, lay.gen_contacts):
        covered[sl] += 1
    for idx in (lay.ret_pos_idx, lay.ret_rot_idx, lay.ret_vel_idx):
        covered[idx.ravel()] += 1
    assert (covered == 1).all()
    assert set(lay.kinds) == {"yaw_vel", "root_vel", "root_y", "rot6d", "pos", "vel", "contact",
                              "ret_pos", "ret_rot6d", "ret_vel"}
    d = lay.to_dict()
    assert d["gen"] == [0, lay.D_gen] and d["ret"] == [lay.D_gen, lay.D]
    assert F.FeatureLayout.from_dim(lay.D).J == J22
    with pytest.raises(ValueError):
        F.FeatureLayout.from_dim(lay.D + 1)


# ----------------------------------------------------------------------------- synthetic exactness


def test_encode_decode_exact_on_synthetic_motion():
    m = _synthetic()
    canon = F.canonicalize(m)
    x = F.encode(m)
    lay = F.FeatureLayout(J22)
    assert x.shape == (len(m.root_pos) - 1, lay.D) and x.dtype == np.float32
    assert np.isfinite(x).all()
    P = canon.positions[:-1]
    # canonical frame: first root at x = z = 0, facing +Z, heights as in the world (floor y = 0)
    assert np.allclose(canon.positions[..., 1], m.positions()[..., 1], atol=1e-9)
    assert np.allclose(canon.positions[0, 0, [0, 2]], 0, atol=1e-9)
    assert np.allclose(canon.forward[0], [0, 0, 1], atol=1e-9)
    xr, xg = x[:, lay.ret], x[:, lay.gen]
    h = m.skeleton.hip_height()
    assert _rms(F.decode_ret_positions(xr, h), P) < 1e-3
    fk = F.decode_ret_fk(xr, m.skeleton, fps=m.fps)
    assert _rms(_fk(fk), P) < 1e-3
    root, phi = F.decode_gen_root(xg, h)
    assert np.abs(root - P[:, 0]).max() < 1e-3
    assert np.abs(F._wrap(phi - canon.heading[:-1])).max() < 1e-5
    assert _rms(F.decode_gen_positions(xg, h), P) < 1e-3
    # with x_gen, even the end-effector rotations (absent from x_ret) come back
    local, _ = F.ret_local_rotations(xr, m.skeleton.parents, x_gen=xg)
    assert np.abs(local - canon.motion.local_rot[:-1]).max() < 1e-4
    full = F.decode_ret_fk(xr, m.skeleton, fps=m.fps, x_gen=xg)
    assert np.abs(np.asarray(full.local_rot) - canon.motion.local_rot[:-1]).max() < 1e-4
    assert np.array_equal(full.contacts, xg[:, lay.gen_contacts] > 0.5) and fk.contacts is None
    leaves = [j for j in range(J22) if not m.skeleton.children(j)]
    assert sorted(m.skeleton.joint_names[j] for j in leaves) == sorted(
        ["Head", "LeftHand", "RightHand", "LeftToeBase", "RightToeBase"])
    fk_local = np.asarray(fk.local_rot)
    assert np.allclose(fk_local[:, leaves], np.eye(3), atol=1e-12)  # T-pose without x_gen


def test_features_are_invariant_to_world_placement():
    m = _synthetic(seed=3)
    from flowcore.motion.motion import Motion

    R = axis_angle_to_matrix(torch.tensor([0.0, 2.1, 0.0], dtype=torch.float64)).numpy()
    local = np.asarray(m.local_rot).copy()
    local[:, 0] = R @ local[:, 0]
    moved = Motion(skeleton=m.skeleton, local_rot=local, root_pos=m.root_pos @ R.T + np.array([300.0, 0.0, -80.0]),
                   fps=m.fps, meta={})
    (a, _), (b, fb) = F.encode_with_frame(m), F.encode_with_frame(moved)
    assert np.abs(a - b).max() < 1e-3
    # the world frame comes back: placing the canonical decode of `moved` gives `moved`
    back = fb.place(F.decode_ret_fk(b[:, F.FeatureLayout(J22).ret], m.skeleton, x_gen=b[:, :F.FeatureLayout(J22).D_gen]))
    assert np.abs(back.positions() - moved.positions()[:-1]).max() < 1e-2
    # heights are not invariant: the floor is the world's y = 0, not the clip's lowest foot
    up = Motion(skeleton=m.skeleton, local_rot=local, root_pos=moved.root_pos + np.array([0.0, 12.0, 0.0]), fps=m.fps,
                meta={})
    lay = F.FeatureLayout(J22)
    assert F.encode(up)[:, lay.gen_root_y] == pytest.approx(b[:, lay.gen_root_y] + 12.0 / m.skeleton.hip_height(),
                                                           abs=1e-5)


def test_yaw_velocity_and_heading_frame_velocity_of_a_rigid_turn():
    """A rigid T-pose character walking on a circle at a known rate: yaw velocity = -rate, the
    heading-frame root velocity points forward (+Z) with the walking speed."""
    from flowcore.motion.motion import Motion

    sk = _skeleton()
    T, rate, speed = 200, 0.02, 2.5  # rad/frame, cm/frame
    phi = rate * np.arange(T)
    local = np.broadcast_to(np.eye(3), (T, sk.num_joints, 3, 3)).copy()
    local[:, 0] = axis_angle_to_matrix(torch.tensor(np.stack([0 * phi, phi, 0 * phi], -1))).numpy()
    fwd = np.stack([np.sin(phi), 0 * phi, np.cos(phi)], -1)
    root = np.cumsum(fwd * speed, 0)
    root[:, 1] = 90.0
    x = F.encode(Motion(skeleton=sk, local_rot=local, root_pos=root, fps=30.0, meta={}))
    mid = slice(20, -20)  # away from the smoothing's ends
    assert np.allclose(x[mid, 0], -rate, atol=1e-4)  # SnapMoGen sign: rate of the world->heading yaw
    # root displacement over one frame: chord of the arc, mostly forward in the heading frame
    h = sk.hip_height()  # lengths are in hip heights
    assert np.allclose(x[mid, 2] * h, speed * np.cos(rate / 2), atol=1e-3)
    assert np.abs(x[mid, 1] * h).max() < speed * np.sin(rate) + 1e-3
    assert np.allclose(x[:, 3] * h, 90.0, atol=1e-4)  # world height, no re-flooring


def test_skeleton_condition_is_the_standing_tpose_frame():
    """S uses the x_ret layout: it equals x_ret of the character standing still in its T-pose."""
    from flowcore.motion.motion import Motion

    sk = _skeleton()
    T = 12
    local = np.broadcast_to(np.eye(3), (T, sk.num_joints, 3, 3)).copy()
    rest = sk.rest_positions()
    feet = [sk.index(r) for r in ("left_ankle", "left_toe", "right_ankle", "right_toe")]
    root = np.tile([5.0, -rest[feet, 1].min(), 7.0], (T, 1))  # lowest foot joint on the floor
    xr = F.encode_ret(Motion(skeleton=sk, local_rot=local, root_pos=root, fps=30.0, meta={}))
    S = F.skeleton_condition(sk)
    assert S.shape == (12 * J22,) and S.dtype == np.float32
    assert np.abs(xr - S[None]).max() < 1e-4
    rows = S.reshape(J22, 12)
    assert np.allclose(rows[:, 3:9], F.IDENTITY_6D) and np.allclose(rows[:, 9:], 0)
    assert rows[0, 0] == 0 and rows[0, 2] == 0 and rows[0, 1] == pytest.approx(1.0)  # [0, 1 hip height, 0]
    toes = [sk.index("left_toe"), sk.index("right_toe")]
    assert np.isclose(rows[toes, 1].min(), 0.0)
    # S holds proportions: a uniformly scaled character has the same S, longer legs change it
    tall = sk.with_offsets(np.asarray(sk.offsets) * 1.2)
    assert np.allclose(F.skeleton_condition(tall), F.skeleton_condition(sk), atol=1e-6)
    legs = np.asarray(sk.offsets).copy()
    for r in ("left_knee", "right_knee", "left_ankle", "right_ankle"):
        legs[sk.index(r)] *= 1.3
    assert np.abs(F.skeleton_condition(sk.with_offsets(legs)) - F.skeleton_condition(sk)).max() > 0.05


def test_decode_fk_on_another_skeleton_keeps_its_bone_lengths():
    m = _synthetic(seed=5)
    xr = F.encode_ret(m)
    target = m.skeleton.with_offsets(np.asarray(m.skeleton.offsets) * np.linspace(0.8, 1.3, J22)[:, None])
    out = F.decode_ret_fk(xr, target)
    P = _fk(out)
    for j, p in enumerate(target.parents):
        if p >= 0:
            assert np.allclose(np.linalg.norm(P[:, j] - P[:, p], axis=-1), target.bone_lengths()[j], atol=1e-6)


def test_heading_decode_is_robust_to_non_orthonormal_outputs():
    m = _synthetic(seed=7)
    xr = F.encode_ret(m).astype(np.float64)
    phi = F.heading_from_ret(xr)
    noisy = xr.copy()
    noisy[:, 3:9] = noisy[:, 3:9] * 1.7 + np.random.default_rng(0).normal(0, 0.01, noisy[:, 3:9].shape)
    assert np.abs(F._wrap(F.heading_from_ret(noisy) - phi)).max() < 0.05


def test_decoders_accept_batches_and_tensors():
    x = np.stack([F.encode(_synthetic(T=60, seed=s)) for s in (1, 2)])
    lay = F.FeatureLayout(J22)
    batched = F.decode_ret_positions(torch.from_numpy(x[..., lay.ret]), 90.0)
    assert batched.shape == (2, 59, J22, 3)
    assert np.allclose(batched[1], F.decode_ret_positions(x[1, :, lay.ret], 90.0))
    root, phi = F.decode_gen_root(x[..., lay.gen], 90.0)
    assert root.shape == (2, 59, 3) and phi.shape == (2, 59)


# ----------------------------------------------------------------------------- real data (acceptance)


def _load(path: Path):
    from flowcore.motion.loading import load_motion

    return load_motion(path, topology="flowreel22")


def _acceptance(m) -> dict[str, float]:
    canon = F.canonicalize(m)
    x = F.encode(m)
    lay = F.FeatureLayout(m.skeleton.num_joints)
    assert np.isfinite(x).all()
    P = canon.positions[:-1]
    xr, h = x[:, lay.ret], m.skeleton.hip_height()
    return {"fk": _rms(_fk(F.decode_ret_fk(xr, m.skeleton, fps=m.fps)), P),
            "direct": _rms(F.decode_ret_positions(xr, h), P),
            "gen_ric": _rms(F.decode_gen_positions(x[:, lay.gen], h), P)}


@pytest.mark.data
def test_real_bandai_clips_decode_within_half_a_centimetre(bandai_files):
    picks = {}
    for p in bandai_files:  # one clip per content
        content = p.name.split("_")[1]
        picks.setdefault(content, p)
    assert len(picks) == 10
    for p in picks.values():
        m = _load(p).resampled(30.0)
        err = _acceptance(m)
        assert err["fk"] < 0.5 and err["direct"] < 0.5 and err["gen_ric"] < 0.5, (p.name, err)


@pytest.mark.data
def test_real_mixamo_clips_decode_within_half_a_centimetre(data_root, mixamo_characters):
    for char in mixamo_characters[:3]:
        for motion in ("Jazz Dancing", "Running Slide", "Zombie Stand Up"):
            m = _load(data_root / "mixamo" / char / f"{motion}.bvh.gz").resampled(30.0)
            err = _acceptance(m)
            assert err["fk"] < 0.5 and err["direct"] < 0.5, (char, motion, err)


@pytest.mark.data
def test_gen_root_drift_over_ten_seconds_of_walking(bandai_files):
    """x_gen root integration over >= 10 s of Bandai walking (the longest walk clips, concatenated
    in the feature domain by chaining their integrated trajectories) drifts < 1% of the path."""
    walks = [p for p in bandai_files if p.name.startswith("dataset-2_walk_")]
    assert walks
    lens = {}
    for p in walks[:40]:
        lens[p] = _load(p).local_rot.shape[0]
    longest = sorted(lens, key=lens.get, reverse=True)
    total_frames, worst = 0, 0.0
    path_len, end_err = 0.0, 0.0
    for p in longest:
        m = _load(p)
        canon = F.canonicalize(m)
        x = F.encode_gen(m)
        root, _ = F.decode_gen_root(x, m.skeleton.hip_height())
        true = canon.positions[:-1, 0]
        step = np.linalg.norm(np.diff(true[:, [0, 2]], axis=0), axis=-1).sum()
        path_len += step
        end_err += float(np.linalg.norm(root[-1, [0, 2]] - true[-1, [0, 2]]))
        worst = max(worst, float(np.linalg.norm(root[:, [0, 2]] - true[:, [0, 2]], axis=-1).max()))
        total_frames += len(x)
        if total_frames >= 10 * m.fps:
            break
    assert total_frames >= 300
    assert path_len > 500  # really walking: > 5 m
    assert end_err / path_len < 0.01 and worst / path_len < 0.01


@pytest.mark.data
def test_contact_channels_match_flowcore_contacts(bandai_files):
    from flowcore.motion.contacts import foot_contacts

    lay = F.FeatureLayout(J22)
    picks = [next(p for p in bandai_files if p.name.startswith(f"dataset-2_{c}_")) for c in ("walk", "run")]
    for p in picks:
        m = _load(p)
        canon = F.canonicalize(m)
        x = F.encode(m)
        ref = np.asarray(foot_contacts(canon.positions, m.skeleton, m.fps))[:-1]
        got = x[:, lay.gen_contacts]
        assert set(np.unique(got)) <= {0.0, 1.0}
        assert np.array_equal(got.astype(bool), ref.astype(bool))
        assert 0.05 < got.mean() < 0.95  # walking and running have both contact and swing frames
        # without stored labels, encode computes the same ones itself
        bare = type(m)(skeleton=m.skeleton, local_rot=m.local_rot, root_pos=m.root_pos, fps=m.fps, meta={})
        assert np.array_equal(F.encode(bare)[:, lay.gen_contacts], got)


def test_heading_from_x_gen_turns_where_x_ret_does_not():
    """decode_ret_fk(heading="gen") integrates x_gen's yaw velocity: on encoded data it agrees with
    the root row's facing, and on features whose root row never turns but whose yaw velocity does
    (what the shipped model generates for turn prompts) it turns by the integrated amount."""
    from flowcore.evaluation.judge import turn_degrees

    m = _synthetic(T=200, turn_rate=0.6)
    x = F.encode(m).astype(np.float64)
    lay = F.FeatureLayout(m.skeleton.num_joints)
    g, r = x[:, lay.gen], x[:, lay.ret]
    a = F.decode_ret_fk(r, m.skeleton, x_gen=g)
    b = F.decode_ret_fk(r, m.skeleton, x_gen=g, heading="gen")
    assert _rms(a.positions(), b.positions()) < 1.0  # cm over 6.6 s of turning: the two agree on real data
    # freeze the root row's facing at frame 0: "ret" no longer turns, "gen" still does
    rows = r.reshape(len(r), -1, 12).copy()
    rows[:, 0, 3:9] = rows[0, 0, 3:9]
    frozen = rows.reshape(len(r), -1)
    still = F.decode_ret_fk(frozen, m.skeleton, x_gen=g)
    turned = F.decode_ret_fk(frozen, m.skeleton, x_gen=g, heading="gen")
    want = turn_degrees(a.positions(), m.skeleton, m.fps)
    assert abs(turn_degrees(still.positions(), m.skeleton, m.fps)) < 15 and abs(want) > 90
    assert turn_degrees(turned.positions(), m.skeleton, m.fps) == pytest.approx(want, abs=5)
    with pytest.raises(ValueError, match="heading"):
        F.decode_ret_fk(r, m.skeleton, heading="gen")  # needs x_gen
    with pytest.raises(ValueError, match="heading"):
        F.decode_ret_fk(r, m.skeleton, x_gen=g, heading="sideways")
