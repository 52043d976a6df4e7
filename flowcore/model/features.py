"""The dual feature representation x = [x_gen ; x_ret] (paper Eq. 1-2), its decoders, and the
skeleton condition vector S.

Every clip is first *canonicalised* (SnapMoGen's recipe, reference notes sec. 1, without its
re-flooring):
- floor: the world's y = 0 is the floor, as it is in the data (Bandai's toe joints stand 4.2 cm
  above it, Mixamo's at about 0) and in every output flowreel renders. Clips are NOT re-floored by
  their lowest foot joints: that sank every motion by the joint-to-sole height, and it put a clip
  that hangs from a ledge for its whole length on the floor;
- facing: across = (L_shoulder - R_shoulder) + (L_hip - R_hip) (clavicle and hip joints, as
  SnapMoGen), forward = across x up, Gaussian-smoothed over time (sigma 5 frames, 'nearest' ends)
  and normalised; the heading rotation R_h(t) is the yaw that takes forward(t) onto +Z;
- the whole clip is yawed so that the (smoothed) forward of the first frame is +Z, and moved so
  that the root of the first frame is at x = z = 0.

Per-frame features use frames t = 0..T-2 with forward differences (v_t = p_{t+1} - p_t), so a
motion of T frames gives T-1 feature frames, and x_gen and x_ret describe the same frames.
Units (representation "scaled-v2"): every channel that is a length (root height, root velocity,
root-relative positions, joint velocities; in x_gen and x_ret alike) is in units of the
character's own hip height h = `Skeleton.hip_height()` (T-pose root height above its lowest foot
joint, cm), taken from the skeleton the motion is on; rotations in 6D, angles in radians, per
*frame* at the motion's frame rate (the dataset resamples everything to one rate, see
flowcore.training.data). Decoding multiplies by the hip height of the skeleton decoded onto. Why: with
absolute centimetres the zero-transport decode of a retarget (encode on S, decode on S') kept the
source's hips (77 cm on a 29 cm character: children floated, giants sank) and the transport had
to learn the rescaling; in hip-height units encode on S -> decode on S' IS the Copy baseline
(rotations copied, root translation scaled by h'/h; flowcore.motion.baselines), so the transport only
has to learn what Mixamo-style retargeting does beyond Copy. Hip height (not T-pose height or leg
length) because it is what Copy scales by, and the root's height and speed scale with the legs.
6D = first two columns of the matrix (flowcore.motion.rotations). The lengths in the tables below are
written in cm for readability; divide by h for the stored value.

x_gen (D_gen = 8 + 12J), SnapMoGen layout:
    [0]           root yaw angular velocity (rad/frame): yaw of R_h(t+1) R_h(t)^T; R_h maps world to
                  heading frame, so this is -d(phi)/frame for the facing angle phi (SnapMoGen's sign:
                  a turn to the character's left, toward +X when facing +Z, is negative)
    [1:3]         root planar velocity (x, z) in the heading frame of frame t (cm/frame)
    [3]           root height y (cm)
    [4:4+6J]      heading-removed GLOBAL joint rotations R_h(t) G_j(t), 6D
    [4+6J:4+9J]   "ric": R_h(t) (p_j - [root_x, 0, root_z]); the root's own row is [0, root_y, 0]
    [4+9J:4+12J]  ric(t+1) - ric(t) (SnapMoGen: difference of consecutive ric positions)
    [4+12J:8+12J] foot contacts (0/1): left heel, left toe, right heel, right toe
                  (heel = ankle joint, toe = toe joint), from flowcore.motion.contacts.foot_contacts

x_ret (D_ret = 12J), AnyTop layout, per joint j a row [p (3); r (6); v (3)]:
    p   the same canonical root-relative heading-frame position as ric (root row [0, root_y, 0])
    r   root row: the heading rotation R_h(t) itself (absolute, so the root orientation is read
        directly and never integrated - the point of this slice, paper Sec. 3.1);
        joint j > 0: the local rotation of j's *parent*, relative to the T-pose (identity = T-pose);
        for children of the root that parent rotation is the heading-removed root rotation
        R_h(t) G_root(t), since the heading itself sits in the root row.
    v   R_h(t) (p_j(t+1) - p_j(t)): world velocity seen in the heading frame of frame t (cm/frame);
        for the root row this is the root velocity (x, y, z).

Why the *parent's* rotation in joint j's slot (AnyTop's choice) and not j's own rotation:
(1) it is the only choice that fits the root: with own rotations the root slot must hold either
the heading or the pelvis orientation, and the other has nowhere to go, whereas with parent
rotations the heading occupies the root row and the pelvis orientation moves into the rows of the
root's children; (2) a joint token then carries the rotation that places *its own* position
relative to its parent (p_j - p_parent = G_parent @ offset_j), the local coupling that the
joint-attention model is meant to learn from the skeleton condition; (3) FK decoding is exact for
every joint position. The cost: end-effector rotations (Head, Hands, ToeBase have no children in
the topology) are not represented in x_ret. `decode_ret_fk` sets them to the T-pose (identity), or,
when `x_gen` is given, takes them from x_gen's global rotations, which do contain them.
Joints with several children (root, chest) appear several times; decoding averages the copies
(identical for encoded data, a denoising mean for network outputs).

Divergences from SnapMoGen (besides the parent-rotation slice, which is AnyTop's):
- 6D column order is flowcore's (first two columns, column-major) instead of SnapMoGen's
  row-major `cont6d`; a fixed permutation, same information.
- the motion is not shifted by one frame: SnapMoGen drops the first BVH frame because its files
  start with a T-pose frame; ours (Bandai, Mixamo) do not, and T-1 frames result from the forward
  differences anyway.
- contacts use flowcore.motion.contacts (thresholds scaled with character height) instead of SnapMoGen's
  fixed 0.11 / [9, 4] cm values, because our characters range from child-size to giant.
- centimetres, not metres, and everything is float64 internally, float32 out.

The skeleton condition S (paper: "position channels = T-pose offsets, rotation identity, velocity
zero") uses exactly the x_ret layout: it is the x_ret frame of the character standing still in its
T-pose with its lowest foot joint on the floor, facing +Z: p = root-relative T-pose positions with
y measured from the lowest contact joint, in hip heights (so the root row is [0, 1, 0] and S holds
the character's proportions; its size is the decode scale), r = identity, v = 0.

The world frame: `encode_with_frame` also returns the rigid map (`WorldFrame`: first-frame root
x, z and facing) that canonicalisation removed; `WorldFrame.place` puts a decoded motion back
there, so edits and retargets start where their source starts and face where it faces.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np
import torch

from flowcore.base.defaults import HEADINGS  # where a decode takes the facing from
from flowcore.motion.kinematics import fk_numpy
from flowcore.motion.rotations import matrix_to_rot6d, rot6d_to_matrix
from flowcore.motion.skeleton import CONTACT_ROLES  # order of the 4 contacts

if TYPE_CHECKING:
    from flowcore.motion.motion import Motion
    from flowcore.motion.skeleton import Skeleton

REPRESENTATION = "scaled-v2"  # lengths in hip heights, world floor (module doc); stored in caches and checkpoints
FACING_SIGMA = 5.0          # frames, Gaussian smoothing of the forward direction (SnapMoGen)
FLOOR_QUANTILE = 0.10       # floor = mean of the lowest 10% of contact-joint heights
IDENTITY_6D = np.array([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])
FACING_ROLES = ("left_shoulder", "right_shoulder", "left_hip", "right_hip")


class FeatureLayout:
    """Where each quantity lives in x = [x_gen ; x_ret] for a J-joint topology.

    Slices over x (absolute indices; x_gen starts at 0 so `gen_*` slices also index x_gen alone):
    `gen`, `ret`, `gen_root_yaw_vel`, `gen_root_vel_xz`, `gen_root_y`, `gen_rot6d`, `gen_ric`,
    `gen_vel`, `gen_contacts`. x_ret is [J, 12] rows; `ret_p`, `ret_r`, `ret_v` slice a row and
    `ret_pos_idx`, `ret_rot_idx`, `ret_vel_idx` ([J, 3] / [J, 6] / [J, 3] int arrays) give the
    absolute indices into x. `kinds` ([D] str) labels every channel for normalisation.
    """

    ret_p = slice(0, 3)
    ret_r = slice(3, 9)
    ret_v = slice(9, 12)

    def __init__(self, J: int):
        if J < 2:
            raise ValueError(f"a feature layout needs at least 2 joints, got {J}")
        self.J = int(J)
        self.D_gen = 8 + 12 * J
        self.D_ret = 12 * J
        self.D = self.D_gen + self.D_ret
        self.gen = slice(0, self.D_gen)
        self.ret = slice(self.D_gen, self.D)
        self.gen_root_yaw_vel = slice(0, 1)
        self.gen_root_vel_xz = slice(1, 3)
        self.gen_root_y = slice(3, 4)
        self.gen_rot6d = slice(4, 4 + 6 * J)
        self.gen_ric = slice(4 + 6 * J, 4 + 9 * J)
        self.gen_vel = slice(4 + 9 * J, 4 + 12 * J)
        self.gen_contacts = slice(4 + 12 * J, 8 + 12 * J)
        base = self.D_gen + 12 * np.arange(J)[:, None]
        self.ret_pos_idx = base + np.arange(0, 3)[None]
        self.ret_rot_idx = base + np.arange(3, 9)[None]
        self.ret_vel_idx = base + np.arange(9, 12)[None]

    @property
    def kinds(self) -> np.ndarray:
        """[D] channel kinds: yaw_vel, root_vel, root_y, rot6d, pos, vel, contact (gen) and
        ret_pos, ret_rot6d, ret_vel (ret). Used to pick normalisation floors."""
        k = np.empty(self.D, dtype=object)
        k[self.gen_root_yaw_vel] = "yaw_vel"
        k[self.gen_root_vel_xz] = "root_vel"
        k[self.gen_root_y] = "root_y"
        k[self.gen_rot6d] = "rot6d"
        k[self.gen_ric] = "pos"
        k[self.gen_vel] = "vel"
        k[self.gen_contacts] = "contact"
        k[self.ret_pos_idx.ravel()] = "ret_pos"
        k[self.ret_rot_idx.ravel()] = "ret_rot6d"
        k[self.ret_vel_idx.ravel()] = "ret_vel"
        return k.astype(str)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able description (stored in checkpoints and the data cache summary)."""
        def s(sl: slice) -> list[int]:
            return [sl.start, sl.stop]
        return {
            "J": self.J, "D_gen": self.D_gen, "D_ret": self.D_ret, "D": self.D,
            "gen": s(self.gen), "ret": s(self.ret),
            "gen_root_yaw_vel": s(self.gen_root_yaw_vel), "gen_root_vel_xz": s(self.gen_root_vel_xz),
            "gen_root_y": s(self.gen_root_y), "gen_rot6d": s(self.gen_rot6d), "gen_ric": s(self.gen_ric),
            "gen_vel": s(self.gen_vel), "gen_contacts": s(self.gen_contacts),
            "ret_row": {"p": s(self.ret_p), "r": s(self.ret_r), "v": s(self.ret_v)},
            "ret_rotation_convention": "parent-local (AnyTop); root row = heading",
            "contacts": ["left_heel", "left_toe", "right_heel", "right_toe"],
            "representation": REPRESENTATION,
            "length_unit": "hip height (Skeleton.hip_height) of the motion's skeleton",
        }

    @classmethod
    def from_dim(cls, D: int) -> "FeatureLayout":
        """Layout from a total feature width D = 8 + 24J."""
        if (D - 8) % 24 or D < 56:
            raise ValueError(f"feature width {D} is not 8 + 24J")
        return cls((D - 8) // 24)

    def __repr__(self) -> str:
        return f"FeatureLayout(J={self.J}, D_gen={self.D_gen}, D_ret={self.D_ret}, D={self.D})"


# ----------------------------------------------------------------------------- helpers


def _yaw_matrix(theta: np.ndarray) -> np.ndarray:
    """Rotation about +Y by theta (rad), [..., 3, 3] float64 (column-vector convention)."""
    c, s = np.cos(theta), np.sin(theta)
    z, o = np.zeros_like(theta), np.ones_like(theta)
    return np.stack([c, z, s, z, o, z, -s, z, c], axis=-1).reshape(*np.shape(theta), 3, 3)


def _wrap(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


def _to6d(m: np.ndarray) -> np.ndarray:
    return matrix_to_rot6d(torch.as_tensor(m)).numpy()


def _from6d(r: np.ndarray) -> np.ndarray:
    return rot6d_to_matrix(torch.as_tensor(np.asarray(r, dtype=np.float64))).numpy()


def _role_indices(skeleton: "Skeleton", roles: Sequence[str]) -> list[int]:
    return [skeleton.index(r) for r in roles]


def _children(parents: Sequence[int]) -> list[list[int]]:
    ch: list[list[int]] = [[] for _ in parents]
    for j, p in enumerate(parents):
        if p >= 0:
            ch[p].append(j)
    return ch


def floor_height(positions: np.ndarray, skeleton: "Skeleton") -> float:
    """Mean of the lowest 10% of contact-joint (ankles, toes) heights over all frames, cm."""
    idx = _role_indices(skeleton, CONTACT_ROLES)
    h = np.sort(np.asarray(positions)[:, idx, 1].ravel())
    n = max(1, int(len(h) * FLOOR_QUANTILE))
    return float(h[:n].mean())


def facing_directions(positions: np.ndarray, skeleton: "Skeleton", sigma: float = FACING_SIGMA) -> np.ndarray:
    """Smoothed unit forward directions [T, 3] (y = 0) from shoulders and hips, see module doc.

    Frames where the torso gives no horizontal direction (e.g. lying exactly sideways) take the
    nearest valid frame's direction (+Z if none is valid)."""
    ls, rs, lh, rh = _role_indices(skeleton, FACING_ROLES)
    P = np.asarray(positions, dtype=np.float64)
    across = (P[:, ls] - P[:, rs]) + (P[:, lh] - P[:, rh])
    across = across / np.maximum(np.linalg.norm(across, axis=-1, keepdims=True), 1e-9)
    fwd = np.cross(across, np.array([0.0, 1.0, 0.0]))  # (-a_z, 0, a_x): planar
    n = np.linalg.norm(fwd, axis=-1)
    valid = n > 1e-3
    if not valid.any():
        fwd = np.tile([0.0, 0.0, 1.0], (len(P), 1))
    elif not valid.all():
        good = np.flatnonzero(valid)
        nearest = good[np.abs(np.arange(len(P))[:, None] - good[None]).argmin(axis=1)]
        fwd = fwd[nearest]
    if sigma > 0 and len(P) > 1:
        from scipy.ndimage import gaussian_filter1d  # here, not at import: scipy.ndimage costs ~0.3 s of start-up

        fwd = gaussian_filter1d(fwd, sigma, axis=0, mode="nearest")
    fwd[:, 1] = 0.0
    n = np.linalg.norm(fwd, axis=-1, keepdims=True)
    bad = n[:, 0] < 1e-9  # smoothing cancelled opposite directions: keep the raw one
    fwd = fwd / np.maximum(n, 1e-12)
    if bad.any():
        fwd[bad] = np.array([0.0, 0.0, 1.0])
    return fwd


@dataclass
class Canonical:
    """A clip in the canonical frame (float64) and the rigid map that took it there:
    p_canonical = R0 @ (p_world - shift), R0 a yaw rotation by `yaw0` rad."""

    motion: "Motion"            # canonical motion (same skeleton, root rotation and root_pos changed)
    positions: np.ndarray       # [T, J, 3] canonical world positions, cm
    global_rot: np.ndarray      # [T, J, 3, 3] canonical global rotations
    forward: np.ndarray         # [T, 3] smoothed unit forward directions, forward[0] = +Z
    heading: np.ndarray         # [T] facing angle phi (rad): forward = (sin phi, 0, cos phi); phi[0] = 0
    yaw0: float                 # rad, rotation applied about +Y
    shift: np.ndarray           # [3] (root_x(0), 0, root_z(0)) subtracted before rotating, cm


def canonicalize(motion: "Motion") -> Canonical:
    """First-frame root to x = z = 0, first-frame facing to +Z; heights unchanged (see module doc)."""
    from flowcore.motion.motion import Motion

    sk = motion.skeleton
    if motion.local_rot.shape[0] < 2:
        raise ValueError("a motion needs at least 2 frames to be encoded")
    local = np.asarray(motion.local_rot, dtype=np.float64)
    root = np.asarray(motion.root_pos, dtype=np.float64)
    _, pos = fk_numpy(local, root, sk.offsets, sk.parents)
    fwd = facing_directions(pos, sk)
    phi0 = float(np.arctan2(fwd[0, 0], fwd[0, 2]))
    R0 = _yaw_matrix(np.array(-phi0))
    shift = np.array([root[0, 0], 0.0, root[0, 2]])  # the floor stays at y = 0
    root_c = (root - shift) @ R0.T
    local_c = local.copy()
    local_c[:, 0] = R0 @ local[:, 0]
    g_c, pos_c = fk_numpy(local_c, root_c, sk.offsets, sk.parents)
    fwd_c = fwd @ R0.T
    heading = np.arctan2(fwd_c[:, 0], fwd_c[:, 2])
    heading[0] = 0.0
    meta = dict(motion.meta)
    meta["canonical"] = {"yaw0": -phi0, "shift": shift.tolist()}
    cm = Motion(skeleton=sk, local_rot=local_c, root_pos=root_c, fps=motion.fps, meta=meta,
                contacts=motion.contacts)
    return Canonical(cm, pos_c, g_c, fwd_c, heading, -phi0, shift)


@dataclass(frozen=True)
class WorldFrame:
    """Where a canonicalised clip was in the world: canonical = R_y(yaw0) (world - (x0, 0, z0)).

    `place` undoes it for a decoded motion, so an edit or a retarget starts where its source starts
    (a retarget's path, decoded on the target's scale, is the source's path scaled by the hip-height
    ratio about that start, as flowcore.motion.baselines.copy_retarget scales it)."""

    yaw0: float  # rad, the yaw canonicalisation applied (minus the first frame's facing angle)
    x0: float    # cm, first-frame root x of the source
    z0: float    # cm, first-frame root z of the source

    @classmethod
    def of(cls, canon: "Canonical") -> "WorldFrame":
        return cls(float(canon.yaw0), float(canon.shift[0]), float(canon.shift[2]))

    def place(self, motion: "Motion") -> "Motion":
        """A canonical-frame motion moved into this world frame (root path and root rotation)."""
        from flowcore.motion.motion import Motion

        Rinv = _yaw_matrix(np.array(-self.yaw0))  # [3, 3] canonical -> world
        root = np.asarray(motion.root_pos, np.float64) @ Rinv.T + np.array([self.x0, 0.0, self.z0])
        local = np.array(motion.local_rot, dtype=np.float64, copy=True)
        local[:, 0] = Rinv @ local[:, 0]
        meta = dict(motion.meta) | {"frame": "world"}
        return Motion(skeleton=motion.skeleton, local_rot=local, root_pos=root, fps=motion.fps, meta=meta,
                      contacts=motion.contacts)


def _contacts_for(canon: Canonical) -> np.ndarray:
    """[T, 4] float contacts: the motion's own labels when present, else flowcore.motion.contacts."""
    m = canon.motion
    if m.contacts is not None and len(m.contacts) == len(canon.positions):
        return np.asarray(m.contacts, dtype=np.float64)
    from flowcore.motion.contacts import foot_contacts

    return np.asarray(foot_contacts(canon.positions, m.skeleton, m.fps), dtype=np.float64)


# ----------------------------------------------------------------------------- encode


def _encode_parts(canon: Canonical) -> tuple[np.ndarray, np.ndarray]:
    sk = canon.motion.skeleton
    P, G = canon.positions, canon.global_rot
    T, J = P.shape[:2]
    Rh = _yaw_matrix(-canon.heading)                       # [T,3,3] world -> heading frame
    theta = -canon.heading                                 # yaw of R_h
    root = P[:, 0]
    rel = P - np.stack([root[:, 0], np.zeros(T), root[:, 2]], -1)[:, None]
    ric = np.einsum("tab,tjb->tja", Rh, rel)               # [T,J,3]
    ric[:, 0, [0, 2]] = 0.0                                # exact zeros for the root row
    Rt = Rh[:-1]
    # ---- x_gen
    yaw_vel = _wrap(theta[1:] - theta[:-1])[:, None]
    root_vel = np.einsum("tab,tb->ta", Rt, root[1:] - root[:-1])
    g_noh = np.einsum("tab,tjbc->tjac", Rt, G[:-1])        # heading-removed global rotations
    contacts = _contacts_for(canon)[:-1]
    x_gen = np.concatenate([
        yaw_vel, root_vel[:, [0, 2]], root[:-1, 1:2],
        _to6d(g_noh).reshape(T - 1, 6 * J),
        ric[:-1].reshape(T - 1, 3 * J),
        (ric[1:] - ric[:-1]).reshape(T - 1, 3 * J),
        contacts,
    ], axis=-1)
    # ---- x_ret
    local = np.asarray(canon.motion.local_rot, dtype=np.float64)[:-1]
    parent_rot = np.empty((T - 1, J, 3, 3))
    parent_rot[:, 0] = Rt
    for j in range(1, J):
        p = sk.parents[j]
        parent_rot[:, j] = g_noh[:, 0] if p == 0 else local[:, p]
    vel = np.einsum("tab,tjb->tja", Rt, P[1:] - P[:-1])
    x_ret = np.concatenate([ric[:-1], _to6d(parent_rot), vel], axis=-1).reshape(T - 1, 12 * J)
    return x_gen, x_ret


def length_mask(J: int) -> np.ndarray:
    """[D] bool: the channels of x = [x_gen ; x_ret] that are lengths (stored in hip heights)."""
    lay = FeatureLayout(J)
    m = np.zeros(lay.D, dtype=bool)
    for sl in (lay.gen_root_vel_xz, lay.gen_root_y, lay.gen_ric, lay.gen_vel):
        m[sl] = True
    m[lay.ret_pos_idx.ravel()] = True
    m[lay.ret_vel_idx.ravel()] = True
    return m


def _scaled_parts(motion: "Motion") -> tuple[np.ndarray, np.ndarray, "Canonical"]:
    """(x_gen, x_ret) in hip heights (float64) and the canonicalisation they were taken in."""
    canon = canonicalize(motion)
    g, r = _encode_parts(canon)
    h = motion.skeleton.hip_height()
    return _scale_lengths(g, 1.0 / h, "gen"), _scale_lengths(r, 1.0 / h, "ret"), canon


def encode_with_frame(motion: "Motion") -> tuple[np.ndarray, WorldFrame]:
    """Motion (T frames) -> (x = [x_gen ; x_ret] [T-1, 8 + 24J] float32 in the canonical frame and
    hip-height units, the WorldFrame it came from)."""
    g, r, canon = _scaled_parts(motion)
    return np.concatenate([g, r], axis=-1).astype(np.float32), WorldFrame.of(canon)


def encode(motion: "Motion") -> np.ndarray:
    """Motion (T frames) -> x = [x_gen ; x_ret], [T-1, 8 + 24J] float32, canonical frame, hip heights."""
    return encode_with_frame(motion)[0]


def encode_gen(motion: "Motion") -> np.ndarray:
    """x_gen only, [T-1, 8 + 12J] float32 (hip heights)."""
    return _scaled_parts(motion)[0].astype(np.float32)


def encode_ret(motion: "Motion") -> np.ndarray:
    """x_ret only, [T-1, 12J] float32 (hip heights)."""
    return _scaled_parts(motion)[1].astype(np.float32)


# ----------------------------------------------------------------------------- decode


def _as_np(x: Any) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def _scale_lengths(x: Any, factor: float, block: str) -> np.ndarray:
    """A float64 copy of x_gen [..., 8+12J] (`block` "gen") or x_ret [..., 12J] ("ret") with its
    length channels times `factor`: 1 / hip height to encode (cm -> hip heights), the hip height
    of the skeleton decoded onto to decode."""
    x = _as_np(x).copy()
    J = (x.shape[-1] - 8) // 12 if block == "gen" else x.shape[-1] // 12
    x[..., length_mask(J)[getattr(FeatureLayout(J), block)]] *= float(factor)
    return x


def _integrate_root(vel_heading_xz: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Root x,z [..., T, 2] from heading-frame velocities [..., T, 2] (frame t -> t+1) and the
    heading yaw theta [..., T] of R_h (world -> heading). Frame 0 is at the origin."""
    c, s = np.cos(theta[..., :-1]), np.sin(theta[..., :-1])
    vx, vz = vel_heading_xz[..., :-1, 0], vel_heading_xz[..., :-1, 1]
    # world = R_h^T v: R_y(theta)^T (vx, 0, vz) = (c vx - s vz, 0, s vx + c vz)
    step = np.stack([c * vx - s * vz, s * vx + c * vz], axis=-1)
    out = np.zeros(vel_heading_xz.shape)
    out[..., 1:, :] = np.cumsum(step, axis=-2)
    return out


def heading_from_ret(x_ret: Any) -> np.ndarray:
    """Facing angle phi [..., T] (rad) from the root row's 6D, projected to a pure yaw (robust to
    network outputs that are not exact yaw rotations)."""
    x = _as_np(x_ret)
    J = x.shape[-1] // 12
    r = x.reshape(*x.shape[:-1], J, 12)[..., 0, 3:9]
    m = _from6d(r)
    # R_h = R_y(theta): first column (cos, 0, -sin), third column (sin, 0, cos)
    theta = np.arctan2(m[..., 0, 2] - m[..., 2, 0], m[..., 0, 0] + m[..., 2, 2])
    return -theta


def decode_gen_root(x_gen: Any, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """x_gen [..., T, 8+12J] (hip heights) -> (root_pos [..., T, 3] cm, heading phi [..., T] rad) by
    integrating the yaw velocity and the heading-frame planar velocity from the canonical start
    (origin, facing +Z); `scale` = hip height (cm) of the skeleton decoded onto. This is the slice
    that drifts when its inputs are imperfect (paper Sec. 3.1)."""
    x = _scale_lengths(x_gen, scale, "gen")
    yaw_vel = x[..., 0]
    theta = np.zeros(yaw_vel.shape)
    theta[..., 1:] = np.cumsum(yaw_vel[..., :-1], axis=-1)
    xz = _integrate_root(x[..., 1:3], theta)
    root = np.stack([xz[..., 0], x[..., 3], xz[..., 1]], axis=-1)
    return root, -theta


def decode_gen_positions(x_gen: Any, scale: float) -> np.ndarray:
    """Joint positions [..., T, J, 3] (cm) from x_gen's ric slice placed on the integrated root
    (SnapMoGen's `recover_from_ric`); `scale` = hip height (cm)."""
    x = _scale_lengths(x_gen, scale, "gen")
    lay = FeatureLayout((x.shape[-1] - 8) // 12)
    root, phi = decode_gen_root(x, 1.0)
    ric = x[..., lay.gen_ric].reshape(*x.shape[:-1], lay.J, 3)
    Rinv = _yaw_matrix(phi)                                  # R_h^T = R_y(-theta) = R_y(phi)
    pos = np.einsum("...ab,...jb->...ja", Rinv, ric)
    pos[..., 0] += root[..., None, 0]
    pos[..., 2] += root[..., None, 2]
    return pos


def decode_ret_root(x_ret: Any, scale: float, phi: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """x_ret [..., T, 12J] (hip heights) -> (root_pos [..., T, 3] cm, heading phi [..., T]): heading
    read directly from the root row's 6D (or the given `phi`, rad), x/z integrated from the root
    row's heading-frame velocity, y = p_y; `scale` = hip height (cm) of the skeleton decoded onto."""
    x = _scale_lengths(x_ret, scale, "ret")
    J = x.shape[-1] // 12
    rows = x.reshape(*x.shape[:-1], J, 12)
    phi = heading_from_ret(x) if phi is None else np.asarray(phi, np.float64)
    xz = _integrate_root(rows[..., 0, [9, 11]], -phi)
    return np.stack([xz[..., 0], rows[..., 0, 1], xz[..., 1]], axis=-1), phi


def decode_ret_positions(x_ret: Any, scale: float, root_xz_from: str | np.ndarray = "velocity") -> np.ndarray:
    """Direct position decode of x_ret [..., T, 12J] (hip heights) -> [..., T, J, 3] (cm, canonical
    frame); `scale` = hip height (cm) of the skeleton decoded onto.

    The p rows are rotated back with the root row's heading and placed on the root trajectory;
    `root_xz_from` = "velocity" integrates the root row's velocity, or give root x,z yourself (cm)
    as an array [..., T, 2] (e.g. from `decode_gen_root`) or [..., T, 3] (y is ignored)."""
    x = _scale_lengths(x_ret, scale, "ret")
    J = x.shape[-1] // 12
    rows = x.reshape(*x.shape[:-1], J, 12)
    root, phi = decode_ret_root(x, 1.0)
    if isinstance(root_xz_from, str):
        if root_xz_from != "velocity":
            raise ValueError(f"root_xz_from must be 'velocity' or an array, got {root_xz_from!r}")
        xz = root[..., [0, 2]]
    else:
        given = _as_np(root_xz_from)
        xz = given[..., [0, 2]] if given.shape[-1] == 3 else given
    pos = np.einsum("...ab,...jb->...ja", _yaw_matrix(phi), rows[..., 0:3])
    pos[..., 0] += xz[..., None, 0]
    pos[..., 2] += xz[..., None, 1]
    return pos


def ret_local_rotations(x_ret: Any, parents: Sequence[int], x_gen: Any | None = None,
                        phi: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Local rotations [..., T, J, 3, 3] (T-pose relative, root = global) and heading phi [..., T]
    from x_ret's parent-rotation slots (see module doc). Leaves get identity, or their rotation
    from x_gen's heading-removed global rotations when `x_gen` is given."""
    x = _as_np(x_ret)
    J = x.shape[-1] // 12
    if len(parents) != J:
        raise ValueError(f"x_ret has {J} joints but the skeleton has {len(parents)}")
    rows = x.reshape(*x.shape[:-1], J, 12)
    phi = heading_from_ret(x) if phi is None else np.asarray(phi, np.float64)
    Rh_T = _yaw_matrix(phi)
    ch = _children(parents)
    lead = x.shape[:-1]
    local = np.broadcast_to(np.eye(3), (*lead, J, 3, 3)).copy()
    for k in range(J):
        if ch[k]:
            r6 = rows[..., ch[k], 3:9].mean(axis=-2)      # average the copies held by k's children
            local[..., k, :, :] = _from6d(r6)
    local[..., 0, :, :] = Rh_T @ local[..., 0, :, :]     # root: undo the heading removal
    if x_gen is not None:
        g = _as_np(x_gen)
        lay = FeatureLayout(J)
        g6 = g[..., lay.gen_rot6d].reshape(*g.shape[:-1], J, 6)
        glob = np.empty_like(local)
        for j in range(J):
            p = parents[j]
            glob[..., j, :, :] = local[..., j, :, :] if p < 0 else glob[..., p, :, :] @ local[..., j, :, :]
            if not ch[j] and p >= 0:
                G = Rh_T @ _from6d(g6[..., j, :])
                local[..., j, :, :] = np.swapaxes(glob[..., p, :, :], -1, -2) @ G
                glob[..., j, :, :] = G
    return local, phi




def integrated_heading(x_gen: Any, x_ret: Any) -> np.ndarray:
    """Facing angle phi [..., T] (rad) integrated from x_gen's root yaw velocity, starting at the
    facing that x_ret's root row gives the first frame."""
    yaw_vel = _as_np(x_gen)[..., 0]  # rad/frame (an angle: no length scaling), -d(phi)/frame
    phi = np.repeat(heading_from_ret(x_ret)[..., :1], yaw_vel.shape[-1], axis=-1)
    phi[..., 1:] -= np.cumsum(yaw_vel[..., :-1], axis=-1)
    return phi


def decode_ret_fk(x_ret: Any, skeleton: "Skeleton", fps: float = 30.0, x_gen: Any | None = None,
                  meta: dict | None = None, heading: str = "ret") -> "Motion":
    """x_ret [T, 12J] (hip heights) -> Motion on `skeleton` (the paper's rendering path): the
    predicted rotations are applied to the fixed skeleton by FK; the root translation comes from the
    root row (x, z integrated from its velocity, y = predicted root height), times the skeleton's
    hip height, so decoding another skeleton's features here is the Copy baseline. Bone lengths are the
    skeleton's by construction. Exact (to float32 precision) for encoded motions. With `x_gen`
    ([T, 8+12J], denormalised) the end-effector rotations and the foot contacts come from it;
    without, end effectors keep the T-pose and contacts are None. `heading`: "ret" reads the facing
    from x_ret's root row (the paper's choice: never integrated, so it cannot drift); "gen" integrates
    x_gen's root yaw velocity from the first frame's facing (needs `x_gen`), which is where this
    model puts a turn (docs/RESULTS.md, "Turns")."""
    from flowcore.motion.motion import Motion

    x = _as_np(x_ret)
    if x.ndim != 2:
        raise ValueError(f"decode_ret_fk expects [T, 12J], got shape {x.shape}")
    if heading not in HEADINGS:
        raise ValueError(f"heading must be one of {HEADINGS}, got {heading!r}")
    if heading == "gen" and x_gen is None:
        raise ValueError("heading='gen' needs x_gen")
    phi = integrated_heading(x_gen, x) if heading == "gen" else None
    local, _ = ret_local_rotations(x, skeleton.parents, x_gen, phi)
    root, _ = decode_ret_root(x, skeleton.hip_height(), phi)
    contacts = None if x_gen is None else contacts_from_gen(x_gen)
    return Motion(skeleton=skeleton, local_rot=local, root_pos=root, fps=float(fps),
                  meta=dict(meta or {}), contacts=contacts)


def contacts_from_gen(x_gen: Any, threshold: float = 0.5) -> np.ndarray:
    """[..., T, 4] bool contacts from x_gen's contact channels (denormalised values)."""
    x = _as_np(x_gen)
    return x[..., -4:] > threshold


# ----------------------------------------------------------------------------- skeleton condition


def skeleton_condition(skeleton: "Skeleton") -> np.ndarray:
    """S [12J] float32 in the x_ret layout: the standing T-pose facing +Z (p: root-relative T-pose
    positions, y from the lowest contact joint, in hip heights: root row [0, 1, 0]), identity
    rotations, zero velocities."""
    rest = np.asarray(skeleton.rest_positions(), dtype=np.float64).copy()
    rest[:, [0, 2]] -= rest[0, [0, 2]]
    idx = _role_indices(skeleton, CONTACT_ROLES)
    rest[:, 1] -= rest[idx, 1].min()
    rest /= skeleton.hip_height()
    J = rest.shape[0]
    S = np.zeros((J, 12))
    S[:, 0:3] = rest
    S[:, 3:9] = IDENTITY_6D
    return S.reshape(12 * J).astype(np.float32)
