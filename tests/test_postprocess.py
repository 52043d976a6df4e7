"""Post-processing (foot locking, leg IK, smoothing) on real clips with injected foot sliding.

Bounds asserted on the Bandai walk (and one Mixamo walk), relative to the slid input:
- foot skate on contact frames drops below 20% of the injected value and below the clean clip's;
- joints outside the legs move exactly as with smoothing alone (<= 3 cm);
- ankles/toes move <= (largest drift deviation from its segment mean) + (largest natural in-contact
  foot motion) + 1.5 cm, which is what pinning each contact segment at its mean position costs;
- knees move <= 2x that (a knee swings out when its hip-ankle distance shrinks);
- bone lengths are unchanged (rotations only) to 1e-9 cm.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from flowcore.motion.bvh import read_bvh
from flowcore.motion.kinematics import forward_kinematics
from flowcore.motion.postprocess import contact_segments, foot_skate, lock_correction, postprocess, smooth_rotations

torch.set_num_threads(1)


# ---------------------------------------------------------------------------------- helpers
def _fk(rot: np.ndarray, root: np.ndarray, offsets: np.ndarray, parents: list[int]) -> np.ndarray:
    return forward_kinematics(torch.from_numpy(rot), torch.from_numpy(root), torch.from_numpy(offsets), parents)[1].numpy()


def load_clip(path: Path, leg_names: dict[str, tuple[str, str, str, str]]):
    """BVH -> (rot, root, offsets, parents, names, legs, fps). A static first joint (Bandai's joint_Root)
    is folded away; constant non-root position channels become offsets."""
    b = read_bvh(path)
    rot, tr, parents = b.local_rotations(), b.local_translations(), b.parents.tolist()
    names = b.joint_names
    root = b.root_positions()
    if names[0] == "joint_Root":
        assert np.allclose(rot[:, 0], np.eye(3)) and np.ptp(root, axis=0).max() == 0
        rot, tr, names = rot[:, 1:], tr[:, 1:], names[1:]
        parents = [-1] + [p - 1 for p in parents[2:]]
        root = tr[:, 0].copy()
    offsets = tr[0].copy()
    ix = {n.split(":")[-1]: i for i, n in enumerate(names)}
    legs = {side: tuple(ix[n] for n in chain) for side, chain in leg_names.items()}
    return rot, root, offsets, parents, names, legs, b.fps


def simple_contacts(pos: np.ndarray, feet: list[int], fps: float, height_cm: float = 5.0, speed_cm_s: float = 30.0) -> np.ndarray:
    """[T, 4] contacts: foot joint within height_cm of its lowest (5th percentile) height and slower
    than speed_cm_s horizontally."""
    y = pos[:, feet, 1]
    v = np.linalg.norm(np.diff(pos[:, feet][:, :, [0, 2]], axis=0), axis=-1) * fps
    v = np.concatenate([v[:1], v])
    return (y < np.percentile(y, 5, axis=0) + height_cm) & (v < speed_cm_s)


def _check_displacement_bounds(P: np.ndarray, change: np.ndarray, drift: np.ndarray, C: np.ndarray, feet: list[int],
                               legs: dict, parents: list[int], names: list[str], label: str,
                               smooth_only_change: np.ndarray) -> None:
    """Pinning a contact joint at its segment mean, on the floor, moves it by at most the drift's and
    its own deviation from the segment mean (horizontal) plus its height above the floor (vertical):
    foot_bound = that + 1.5 cm (blending, smoothing). Joints below a knee get foot_bound, the knees
    and everything hanging from the thighs (Mixamo sleeves) 2 x foot_bound. All other joints move
    exactly as much as with smoothing alone (locking and IK never touch them), which is <= 3 cm
    (the ~0.1 s moving average: 0.5 cm on the Bandai walk, 2.5 cm for Mixamo catwalk fingertips)."""
    disp = np.linalg.norm(change, axis=-1).max(axis=0)  # [J]
    drift_dev = foot_dev = height_dev = 0.0
    for ch, j in enumerate(feet):
        floor = np.median(P[C[:, ch], j, 1])
        for s, e in contact_segments(C[:, ch]):
            drift_dev = max(drift_dev, np.linalg.norm(drift[s:e] - drift[s:e].mean(0), axis=1).max())
            d = P[s:e, j] - P[s:e, j].mean(0)
            foot_dev = max(foot_dev, np.linalg.norm(d[:, [0, 2]], axis=1).max())
            height_dev = max(height_dev, np.abs(P[s:e, j, 1] - floor).max())
    foot_bound = drift_dev + foot_dev + height_dev + 1.5

    def below(j: int, anc: set[int]) -> bool:
        while j >= 0:
            if j in anc:
                return True
            j = parents[j]
        return False

    hips = {c[0] for c in legs.values()}
    ankles = {c[2] for c in legs.values()}
    cls = {}
    for j in range(len(names)):
        if below(j, ankles):
            cls[j] = ("foot", foot_bound)
        elif below(j, hips) and j not in hips:
            cls[j] = ("thigh/knee", 2 * foot_bound)
        else:
            cls[j] = ("rest", 3.0)
            np.testing.assert_allclose(change[:, j], smooth_only_change[:, j], atol=1e-9)
        assert disp[j] <= cls[j][1], (names[j], cls[j], disp[j])
    worst = {k: max(disp[j] for j in cls if cls[j][0] == k) for k in ("foot", "thigh/knee", "rest")}
    print(f"{label}: max displacement (cm) " + ", ".join(f"{k} {v:.2f}" for k, v in worst.items())
          + f"; foot bound {foot_bound:.2f}")


BANDAI_LEGS = {"left": ("UpperLeg_L", "LowerLeg_L", "Foot_L", "Toes_L"),
               "right": ("UpperLeg_R", "LowerLeg_R", "Foot_R", "Toes_R")}
MIXAMO_LEGS = {"left": ("LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase"),
               "right": ("RightUpLeg", "RightLeg", "RightFoot", "RightToeBase")}


def _clip(data_root: Path, which: str):
    if which == "bandai":
        return load_clip(data_root / "bandai2" / "data" / "dataset-2_walk_normal_001.bvh.gz", BANDAI_LEGS)
    return load_clip(data_root / "mixamo" / "Kaya" / "Catwalk Walk.bvh.gz", MIXAMO_LEGS)


# ---------------------------------------------------------------------------------- real clips
@pytest.mark.data
@pytest.mark.parametrize("which", ["bandai", "mixamo"])
def test_injected_sliding_is_removed_within_bounds(which: str, data_root: Path) -> None:
    rot, root, offsets, parents, names, legs, fps = _clip(data_root, which)
    P = _fk(rot, root, offsets, parents)
    feet = [legs["left"][2], legs["left"][3], legs["right"][2], legs["right"][3]]
    C = simple_contacts(P, feet, fps)
    assert 0.2 < C.mean() < 0.8, "contact labels look wrong for a walk"
    skate_clean = foot_skate(P, C, feet, fps)

    # inject sliding: the body drifts at 14 cm/s whenever a foot is planted
    drift = np.cumsum(C.any(1)[:, None] * np.array([12.0, 0.0, 8.0]) / fps, axis=0)
    root_slid = root + drift
    P_slid = _fk(rot, root_slid, offsets, parents)
    skate_slid = foot_skate(P_slid, C, feet, fps)
    assert skate_slid > skate_clean + 8.0

    rot_out, root_out = postprocess(rot, root_slid, offsets, parents, legs, C, fps)
    P_out = _fk(rot_out, root_out, offsets, parents)
    skate_out = foot_skate(P_out, C, feet, fps)
    print(f"{which}: foot skate clean {skate_clean:.2f}, slid {skate_slid:.2f}, post-processed {skate_out:.2f} cm/s")
    assert skate_out < 0.2 * skate_slid and skate_out < skate_clean

    # displacement bounds relative to the slid input
    r_s, rp_s = postprocess(rot, root_slid, offsets, parents, legs, C, fps, foot_lock=False)
    _check_displacement_bounds(P, P_out - P_slid, drift, C, feet, legs, parents, names, which,
                               _fk(r_s, rp_s, offsets, parents) - P_slid)

    # rotations only: bone lengths unchanged, rotations proper
    bones = [j for j in range(1, len(names))]
    lengths = np.linalg.norm(P_out[:, bones] - P_out[:, [parents[j] for j in bones]], axis=-1)
    np.testing.assert_allclose(lengths, np.broadcast_to(np.linalg.norm(offsets[bones], axis=-1), lengths.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(rot_out), 1.0, atol=1e-9)
    np.testing.assert_allclose(rot_out @ np.swapaxes(rot_out, -1, -2), np.broadcast_to(np.eye(3), rot_out.shape), atol=1e-9)


@pytest.mark.data
def test_switches(data_root: Path) -> None:
    rot, root, offsets, parents, names, legs, fps = _clip(data_root, "bandai")
    P = _fk(rot, root, offsets, parents)
    feet = [legs["left"][2], legs["left"][3], legs["right"][2], legs["right"][3]]
    C = simple_contacts(P, feet, fps)
    drift = np.cumsum(C.any(1)[:, None] * np.array([12.0, 0.0, 8.0]) / fps, axis=0)
    root_slid = root + drift
    P_slid = _fk(rot, root_slid, offsets, parents)
    skate_slid = foot_skate(P_slid, C, feet, fps)

    # everything off (and IK without lock targets): unchanged
    for kw in (dict(foot_lock=False, ik=False, smooth=False), dict(foot_lock=False, ik=True, smooth=False)):
        r, rp = postprocess(rot, root_slid, offsets, parents, legs, C, fps, **kw)
        np.testing.assert_array_equal(r, rot)
        np.testing.assert_array_equal(rp, root_slid)
    # smoothing only: small changes, sliding stays
    r, rp = postprocess(rot, root_slid, offsets, parents, legs, C, fps, foot_lock=False)
    Ps = _fk(r, rp, offsets, parents)
    assert np.linalg.norm(Ps - P_slid, axis=-1).max() < 2.5
    assert foot_skate(Ps, C, feet, fps) > 0.8 * skate_slid
    # lock + IK without smoothing: feet pinned on contact frames (but for the few unreachable frames)
    r, rp = postprocess(rot, root_slid, offsets, parents, legs, C, fps, smooth=False)
    np.testing.assert_array_equal(rp, root_slid)
    assert foot_skate(_fk(r, rp, offsets, parents), C, feet, fps) < 0.1 * skate_slid
    # lock without IK: a root shift only, so the whole body moves rigidly, and sliding drops somewhat
    r, rp = postprocess(rot, root_slid, offsets, parents, legs, C, fps, ik=False, smooth=False)
    np.testing.assert_array_equal(r, rot)
    assert foot_skate(_fk(r, rp, offsets, parents), C, feet, fps) < 0.9 * skate_slid
    # float32 in, float32 out
    r32, rp32 = postprocess(rot.astype(np.float32), root_slid.astype(np.float32), offsets, parents, legs, C, fps)
    assert r32.dtype == np.float32 and rp32.dtype == np.float32


@pytest.mark.data
def test_clean_clip_changes_little(data_root: Path) -> None:
    """On clean mocap the post-processing only removes the small natural contact sliding."""
    rot, root, offsets, parents, names, legs, fps = _clip(data_root, "bandai")
    P = _fk(rot, root, offsets, parents)
    feet = [legs["left"][2], legs["left"][3], legs["right"][2], legs["right"][3]]
    C = simple_contacts(P, feet, fps)
    r, rp = postprocess(rot, root, offsets, parents, legs, C, fps)
    P2 = _fk(r, rp, offsets, parents)
    print(f"clean: foot skate {foot_skate(P, C, feet, fps):.2f} -> {foot_skate(P2, C, feet, fps):.2f} cm/s")
    assert foot_skate(P2, C, feet, fps) < 0.5 * foot_skate(P, C, feet, fps)
    r_s, rp_s = postprocess(rot, root, offsets, parents, legs, C, fps, foot_lock=False)
    _check_displacement_bounds(P, P2 - P, np.zeros_like(root), C, feet, legs, parents, names, "clean",
                               _fk(r_s, rp_s, offsets, parents) - P)
    # horizontal-only locking leaves heights alone: the heel may rise at heel-off, knees move less
    r, rp = postprocess(rot, root, offsets, parents, legs, C, fps, lock_height="free")
    P3 = _fk(r, rp, offsets, parents)
    assert foot_skate(P3, C, feet, fps) < 0.5 * foot_skate(P, C, feet, fps)
    assert np.linalg.norm(P3 - P, axis=-1).max() < np.linalg.norm(P2 - P, axis=-1).max()


# ---------------------------------------------------------------------------------- building blocks
def test_contact_segments_gap_closing_and_min_length() -> None:
    m = np.array([1, 1, 0, 1, 1, 0, 0, 1, 0, 0, 1, 1, 1], dtype=bool)
    assert contact_segments(m) == [(0, 5), (10, 13)]
    assert contact_segments(m, min_frames=1, max_gap=0) == [(0, 2), (3, 5), (7, 8), (10, 13)]
    assert contact_segments(np.zeros(5, bool)) == []


def test_lock_correction_pins_and_blends_smoothly() -> None:
    T = 60
    pos = np.stack([np.linspace(0, 59, T), np.full(T, 3.0), np.zeros(T)], axis=1)  # slides 1 cm/frame
    mask = np.zeros(T, bool)
    mask[20:40] = True
    delta, w = lock_correction(pos, mask, blend_frames=5, floor_y=2.0)
    locked = pos + delta
    np.testing.assert_allclose(locked[20:40], np.broadcast_to([29.5, 2.0, 0.0], (20, 3)))  # mean x, floor y
    assert (w[20:40] == 1).all() and (w[:14] == 0).all() and (w[46:] == 0).all()
    np.testing.assert_array_equal(delta[:14], 0)
    np.testing.assert_array_equal(delta[46:], 0)
    assert 0 < w[17] < 1 and np.all(np.diff(w[14:21]) > 0) and np.all(np.diff(w[39:46]) < 0)
    # no jumps: the corrected trajectory moves at most ~ the original speed plus the blended correction
    step = np.abs(np.diff(locked[:, 0]))
    assert step.max() < 4.0  # a hard switch would jump 10 cm at the segment ends


def test_smooth_rotations_sign_flips_and_constant_rotation() -> None:
    from scipy.spatial.transform import Rotation

    T = 20
    ang = np.linspace(0, 2.5, T)  # through q-sign changes of any converter
    rot = Rotation.from_rotvec(np.outer(ang, [0, 1, 0]) * 1.2).as_matrix()[:, None]
    out = smooth_rotations(rot, 5)
    # a rotation at constant angular velocity is unchanged by the symmetric average; at the two ends
    # the point-reflected padding is a linear (not spherical) extrapolation: ~1e-4 there
    np.testing.assert_allclose(out[2:-2], rot[2:-2], atol=1e-9)
    np.testing.assert_allclose(out, rot, atol=1e-3)
    const = np.broadcast_to(Rotation.from_rotvec([0.3, 3.0, -0.2]).as_matrix(), (T, 1, 3, 3))
    np.testing.assert_allclose(smooth_rotations(np.ascontiguousarray(const), 5), const, atol=1e-12)


def test_foot_skate_metric() -> None:
    T = 11
    pos = np.zeros((T, 2, 3))
    pos[:, 0, 0] = np.arange(T) * 0.5  # 0.5 cm/frame = 15 cm/s at 30 fps
    pos[:, 1, 1] = np.arange(T) * 3.0  # vertical motion does not count
    c = np.zeros((T, 4), bool)
    c[:, 0] = True
    c[:, 1] = True
    assert abs(foot_skate(pos, c, [0, 1, 0, 1], 30.0) - 7.5) < 1e-12  # mean of 15 and 0
    assert np.isnan(foot_skate(pos, np.zeros((T, 4), bool), [0, 1, 0, 1], 30.0))
