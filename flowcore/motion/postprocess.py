"""Motion post-processing (paper Sec. Motion Post-Processing; reference notes section 5).

Three switchable steps, on plain arrays so that any caller (generation, editing, retargeting, tests
on real clips) can use them:

1. Foot locking: on each heel/toe contact segment the joint is pinned to one position (the mean of
   its horizontal position over the segment, at the joint's floor-contact height); the correction
   fades in and out over `blend_frames` frames around the segment with a smoothstep weight, so there
   are no jumps.
2. Leg IK: each leg (hip -> knee -> ankle) is solved analytically (flowcore.motion.kinematics.two_bone_ik)
   so the ankle reaches its locked target while the hips stay where they are; the foot keeps its
   world orientation except for the small turn that puts the toe on its own target. Only rotations
   change, so bone lengths are preserved exactly. Without IK (ik=False) the lock is applied as a
   horizontal root shift instead (cruder: both feet share one correction).
3. Smoothing: centred moving average of the root translation and of every joint's local rotation
   (quaternions, sign-aligned along time, averaged, renormalised).

Units: centimetres, seconds; Y up; arrays [T, J, ...] in frames.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
import torch

from flowcore.motion.kinematics import fk_numpy, two_bone_ik
from flowcore.motion.rotations import matrix_to_quat, quat_to_matrix, rotation_between

#: contact channel order used everywhere in flowreel
CONTACT_CHANNELS = ("left_heel", "left_toe", "right_heel", "right_toe")
_SIDE_CHANNELS = {"left": (0, 1), "right": (2, 3), "L": (0, 1), "R": (2, 3), "l": (0, 1), "r": (2, 3)}


def contact_segments(mask: np.ndarray, min_frames: int = 2, max_gap: int = 1) -> list[tuple[int, int]]:
    """Runs [start, end) of True in a [T] bool mask; gaps of <= max_gap frames are closed first,
    runs shorter than min_frames dropped (single-frame flicker of predicted contacts)."""
    m = np.asarray(mask, dtype=bool).copy()
    T = len(m)
    if max_gap > 0 and m.any():
        idx = np.flatnonzero(m)
        gaps = np.diff(idx) - 1
        for i in np.flatnonzero((gaps > 0) & (gaps <= max_gap)):
            m[idx[i] + 1: idx[i + 1]] = True
    edges = np.diff(np.concatenate([[0], m.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return [(int(s), int(e)) for s, e in zip(starts, ends) if e - s >= min_frames and e <= T]


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def lock_correction(pos: np.ndarray, mask: np.ndarray, blend_frames: int, floor_y: float | None,
                    min_frames: int = 2, free_height: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Correction that pins one joint on its contact segments, with smooth blend in/out.

    pos [T, 3] joint trajectory (cm), mask [T] contact. Returns (delta [T, 3], weight [T]):
    pos + delta is the locked trajectory; weight is 1 on contact, fading to 0 over blend_frames.
    Inside a segment delta = lock - pos[t]; before/after it the boundary correction decays with a
    smoothstep, so the swing keeps its shape and nothing jumps. The lock's height is floor_y when
    given, else the segment's mean height; free_height leaves heights untouched (horizontal lock).
    """
    T = len(pos)
    delta = np.zeros((T, 3))
    weight = np.zeros(T)
    b = max(int(blend_frames), 0)
    for s, e in contact_segments(mask, min_frames=min_frames):
        lock = pos[s:e].mean(axis=0)
        if floor_y is not None:
            lock[1] = floor_y
        inside = lock[None] - pos[s:e]
        if free_height:
            inside[:, 1] = 0.0
        take = weight[s:e] < 1.0
        delta[s:e][take] = inside[take]
        weight[s:e] = 1.0
        for t0, d0, direction in ((s, inside[0], -1), (e - 1, inside[-1], 1)):
            for k in range(1, b + 1):
                t = t0 + direction * k
                if not 0 <= t < T:
                    break
                w = float(_smoothstep(np.array(1.0 - k / (b + 1.0))))
                if w > weight[t]:
                    weight[t] = w
                    delta[t] = w * d0
    return delta, weight


def moving_average(x: np.ndarray, window: int) -> np.ndarray:
    """Centred moving average along axis 0 (odd window). The ends are padded by point reflection
    (2 x[0] - x[k]), so straight-line motion, e.g. a walking root, passes unchanged, ends included."""
    if window <= 1 or len(x) < 2:
        return x
    h = min(window // 2, len(x) - 1)
    window = 2 * h + 1
    head = 2 * x[:1] - x[1: h + 1][::-1]
    tail = 2 * x[-1:] - x[-h - 1: -1][::-1]
    padded = np.concatenate([head, x, tail], axis=0)  # [T + 2h, ...]
    # running sum (what scipy's uniform_filter1d does; numpy here because importing scipy.ndimage
    # costs ~0.3 s of every command's start-up): row i = mean of padded[i : i + window]
    c = np.cumsum(np.concatenate([np.zeros_like(padded[:1]), padded], axis=0), axis=0)
    return (c[window:] - c[:-window]) / window


def smooth_rotations(local_rot: np.ndarray, window: int) -> np.ndarray:
    """Moving average of rotations [T, J, 3, 3] along T: quaternions are sign-aligned frame to frame
    (q and -q are the same rotation), averaged over `window` frames and renormalised. For the small
    windows used here this is the chordal L2 mean of the rotations."""
    if window <= 1 or len(local_rot) < 2:
        return local_rot
    q = matrix_to_quat(torch.from_numpy(np.ascontiguousarray(local_rot, dtype=np.float64))).numpy()
    flip = np.sign((q[1:] * q[:-1]).sum(-1))
    flip[flip == 0] = 1.0
    sign = np.concatenate([np.ones((1, q.shape[1])), np.cumprod(flip, axis=0)], axis=0)
    q = q * sign[..., None]
    q = moving_average(q, window)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return quat_to_matrix(torch.from_numpy(q)).numpy()


def _floor_height(y: np.ndarray, mask: np.ndarray) -> float | None:
    return float(np.median(y[mask])) if mask.any() else None


def postprocess(
    local_rot: np.ndarray,
    root_pos: np.ndarray,
    offsets: np.ndarray,
    parents: Sequence[int],
    leg_chains: Mapping[str, tuple[int, int, int, int]],
    contacts: np.ndarray,
    fps: float,
    foot_lock: bool = True,
    ik: bool = True,
    smooth: bool = True,
    blend_frames: int | None = None,
    smooth_window: int | None = None,
    lock_height: str = "floor",
    min_contact_frames: int = 2,
    repin: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Foot locking + leg IK + light smoothing. Returns new (local_rot [T, J, 3, 3], root_pos [T, 3]).

    local_rot [T, J, 3, 3], root_pos [T, 3] cm, offsets [J, 3] cm, parents [J] (parents[j] < j);
    leg_chains: side -> (hip, knee, ankle, toe) joint indices, sides "left"/"right" (or "L"/"R");
    contacts [T, 4] bool in CONTACT_CHANNELS order (L heel = ankle joint, L toe, R heel, R toe);
    fps: frames per second. blend_frames: fade length around each contact segment (default
    0.15 s); smooth_window: moving-average width in frames (odd; default ~0.1 s, at least 3).
    lock_height: "floor" pins at the joint's median contact height over the clip (a flat floor),
    "segment" at its mean height over each segment, "free" pins horizontally only (heels may rise
    at heel-off; knees move less when contact labels include heel-off frames).
    repin: after smoothing, solve the legs once more so planted feet stay planted (smoothing alone
    lets them drift by up to ~1.5 cm/s of skate). Bone lengths are unchanged (rotations only).
    """
    local_rot = np.asarray(local_rot)
    out_dtype = local_rot.dtype if local_rot.dtype in (np.float32, np.float64) else np.float64
    rot = np.array(local_rot, dtype=np.float64)
    root = np.array(root_pos, dtype=np.float64)
    offsets = np.asarray(offsets, dtype=np.float64)
    contacts = np.asarray(contacts, dtype=bool)
    parents = [int(p) for p in parents]
    T, J = rot.shape[:2]
    if rot.shape != (T, J, 3, 3) or root.shape != (T, 3) or offsets.shape != (J, 3) or len(parents) != J:
        raise ValueError(f"shape mismatch: local_rot {rot.shape}, root_pos {root.shape}, offsets {offsets.shape}, "
                         f"parents {len(parents)}")
    if contacts.shape != (T, 4):
        raise ValueError(f"contacts must be [T, 4] = [{T}, 4], got {contacts.shape}")
    blend = int(round(0.15 * fps)) if blend_frames is None else int(blend_frames)
    window = max(3, int(round(0.1 * fps)) | 1) if smooth_window is None else int(smooth_window)

    targets: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    if foot_lock and T > 1:
        p = fk_numpy(rot, root, offsets, parents)[1]
        if lock_height not in ("floor", "segment", "free"):
            raise ValueError(f"lock_height must be 'floor', 'segment' or 'free', got {lock_height!r}")
        targets = _lock_targets(p, contacts, leg_chains, blend, lock_height, min_contact_frames)
        if ik:
            rot = _legs_ik(rot, root, offsets, parents, leg_chains, targets)
        else:  # crude fallback: one horizontal root shift per frame, weighted over the planted feet
            shift, wsum = np.zeros((T, 3)), np.zeros(T)
            for side, (_, _, ankle, _) in leg_chains.items():
                ank_t, _, w = targets[side]
                # the correction is already faded by w in blend frames: sum(d) / max(sum(w), 1) is
                # the w-weighted mean of the per-foot full corrections d / w
                shift += (ank_t - p[:, ankle]) * np.array([1.0, 0.0, 1.0])
                wsum += w
            root = root + shift / np.maximum(wsum, 1.0)[:, None]

    if smooth and T > 2 and window > 1:
        root = moving_average(root, window)
        rot = smooth_rotations(rot, window)
        if targets and ik and repin:
            # smoothing moved the planted feet a little: pin them again (contact frames exactly,
            # blend frames partially), keeping the smoothed motion everywhere else
            p = fk_numpy(rot, root, offsets, parents)[1]
            again = {}
            for side, (_, _, ankle, toe) in leg_chains.items():
                ank_t, toe_t, w = targets[side]
                wc = w[:, None]
                again[side] = (p[:, ankle] + wc * (ank_t - p[:, ankle]), p[:, toe] + wc * (toe_t - p[:, toe]), w)
            rot = _legs_ik(rot, root, offsets, parents, leg_chains, again)
    return rot.astype(out_dtype), root.astype(out_dtype)


def _lock_targets(p: np.ndarray, contacts: np.ndarray, leg_chains: Mapping[str, tuple[int, int, int, int]],
                  blend: int, lock_height: str, min_frames: int) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per side: (ankle target [T, 3], toe target [T, 3], lock weight [T]) from heel/toe contacts."""
    out = {}
    for side, (_, _, ankle, toe) in leg_chains.items():
        if side not in _SIDE_CHANNELS:
            raise ValueError(f"unknown leg side {side!r}; expected 'left'/'right' (or 'L'/'R')")
        ch_heel, ch_toe = _SIDE_CHANNELS[side]
        heel_m, toe_m = contacts[:, ch_heel], contacts[:, ch_toe]
        floor = lock_height == "floor"
        free = lock_height == "free"
        fy_heel = _floor_height(p[:, ankle, 1], heel_m) if floor else None
        fy_toe = _floor_height(p[:, toe, 1], toe_m) if floor else None
        d_heel, w_heel = lock_correction(p[:, ankle], heel_m, blend, fy_heel, min_frames, free)
        d_toe, w_toe = lock_correction(p[:, toe], toe_m, blend, fy_toe, min_frames, free)
        # heel free but toe planted (push-off): the whole foot follows the toe, and vice versa
        d_ankle = d_heel + (1.0 - w_heel)[:, None] * d_toe
        d_toe_all = d_toe + (1.0 - w_toe)[:, None] * d_ankle
        out[side] = (p[:, ankle] + d_ankle, p[:, toe] + d_toe_all, np.maximum(w_heel, w_toe))
    return out


def _legs_ik(rot: np.ndarray, root: np.ndarray, offsets: np.ndarray, parents: list[int],
             leg_chains: Mapping[str, tuple[int, int, int, int]],
             targets: Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray]]) -> np.ndarray:
    """Solve every leg toward its targets on the frames where its lock weight is > 0."""
    rot = rot.copy()
    g, p = fk_numpy(rot, root, offsets, parents)
    for side, chain in leg_chains.items():
        ank_t, toe_t, w = targets[side]
        active = np.flatnonzero(w > 0)
        if active.size:
            _solve_leg(rot, g, p, parents, chain, ank_t, toe_t, active)
    return rot


def _solve_leg(rot: np.ndarray, g: np.ndarray, p: np.ndarray, parents: list[int], chain: tuple[int, int, int, int],
               ankle_target: np.ndarray, toe_target: np.ndarray, frames: np.ndarray) -> None:
    """Two-bone IK of one leg on `frames`, writing new local rotations of hip, knee and ankle into rot.

    The knee bends toward its current bend direction; for an (almost) straight leg toward the foot's
    forward direction, which is where knees bend. The foot keeps its world orientation, then turns
    minimally so the toe points at its target.
    """
    hip, knee, ankle, toe = chain
    f = frames
    a, b, c, tp = (torch.from_numpy(p[f, j]) for j in (hip, knee, ankle, toe))
    target = torch.from_numpy(ankle_target[f])
    leg = (b - a).norm(dim=-1, keepdim=True) + (c - b).norm(dim=-1, keepdim=True)
    mid_dir = c - a
    mid_dir = mid_dir / mid_dir.norm(dim=-1, keepdim=True).clamp(min=1e-9)
    bend = (b - a) - ((b - a) * mid_dir).sum(-1, keepdim=True) * mid_dir
    fwd = tp - c
    fwd = fwd - (fwd * mid_dir).sum(-1, keepdim=True) * mid_dir
    fwd = fwd / fwd.norm(dim=-1, keepdim=True).clamp(min=1e-9)
    bend_n = bend.norm(dim=-1, keepdim=True)
    s = (bend_n / (0.02 * leg)).clamp(max=1.0)  # straight within ~1 degree: use the foot's forward
    pole = s * bend / bend_n.clamp(min=1e-9) + (1 - s) * fwd
    r_a, r_b = two_bone_ik(a, b, c, target, pole)
    g_hip = r_a @ torch.from_numpy(g[f, hip])
    g_knee = r_b @ r_a @ torch.from_numpy(g[f, knee])
    # ankle position after IK (equals target when reachable); foot keeps world orientation, then
    # swings so the toe points at its own target
    b_new = a + (r_a @ (b - a)[..., None])[..., 0]
    c_new = b_new + (r_b @ r_a @ (c - b)[..., None])[..., 0]
    toe_rigid = tp - c + c_new
    r_toe = rotation_between(toe_rigid - c_new, torch.from_numpy(toe_target[f]) - c_new)
    g_ankle = r_toe @ torch.from_numpy(g[f, ankle])
    g_parent = torch.from_numpy(g[f, parents[hip]])
    rot[f, hip] = (g_parent.transpose(-1, -2) @ g_hip).numpy()
    rot[f, knee] = (g_hip.transpose(-1, -2) @ g_knee).numpy()
    rot[f, ankle] = (g_knee.transpose(-1, -2) @ g_ankle).numpy()
    # keep g/p consistent for a later leg sharing no joints (legs are independent chains)
    g[f, hip], g[f, knee], g[f, ankle] = g_hip.numpy(), g_knee.numpy(), g_ankle.numpy()


def foot_skate(positions: np.ndarray, contacts: np.ndarray, foot_joints: Sequence[int], fps: float) -> float:
    """Mean horizontal speed (cm/s) of foot joints while in contact (paper: "Foot Skate").

    positions [T, J, 3] cm, contacts [T, 4] bool, foot_joints: the joint of each contact channel
    (L heel/ankle, L toe, R heel/ankle, R toe). A frame pair (t, t+1) counts when the channel is in
    contact on both frames. NaN when there is no contact at all.
    """
    positions = np.asarray(positions, dtype=np.float64)
    contacts = np.asarray(contacts, dtype=bool)
    speeds = []
    for ch, j in enumerate(foot_joints):
        both = contacts[1:, ch] & contacts[:-1, ch]
        v = np.linalg.norm(np.diff(positions[:, j, [0, 2]], axis=0), axis=-1) * fps
        speeds.append(v[both])
    allv = np.concatenate(speeds) if speeds else np.zeros(0)
    return float(allv.mean()) if allv.size else float("nan")


def leg_chains_of(skeleton) -> dict[str, tuple[int, int, int, int]]:
    """(hip, knee, ankle, toe) joint indices per side from the skeleton's roles."""
    return {side: tuple(skeleton.index(f"{side}_{r}") for r in ("hip", "knee", "ankle", "toe"))
            for side in ("left", "right")}


def postprocess_motion(motion, **kw):
    """`postprocess` on a flowcore.motion.motion.Motion whose contacts are set (e.g. predicted by the model);
    returns a new Motion with `meta["postprocess"]` recording the options."""
    from flowcore.motion.motion import Motion

    if motion.contacts is None:
        motion = motion.with_contacts()
    rot, root = postprocess(np.asarray(motion.local_rot, np.float64), motion.root_pos, np.asarray(motion.skeleton.offsets),
                            list(motion.skeleton.parents), leg_chains_of(motion.skeleton), motion.contacts,
                            motion.fps, **kw)
    meta = dict(motion.meta) | {"postprocess": {"foot_lock": True, "ik": True, "smooth": True} | kw}
    return Motion(motion.skeleton, rot, root, motion.fps, meta, motion.contacts)
