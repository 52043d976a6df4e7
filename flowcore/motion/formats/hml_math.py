"""HumanML3D's motion representation, forward and back, in float64 numpy.

Re-implemented from the published processing (HumanML3D `motion_representation.py`,
`common/skeleton.py`, `common/quaternion.py`, `paramUtil.py`; MIT licence) rather than imported,
because that code is a script (it loads example files at import) and runs in float32. The algorithms
are the same step for step, quirks included where they shape the features models were trained on
(the IK's hip term of the facing direction has the opposite sign of process_file's; each chain's
first rotation is taken relative to the root's facing). Two deliberate differences, both so that
`recover_from_ric(features(j)) == j` holds on processed joints (docs/FORMATS.md):

* frame 0 faces +Z by the *smoothed* facing direction (the one recover_from_ric assumes is +Z),
  not only by the raw one; HumanML3D's own recovered joints come back turned by their difference;
* the per-frame root yaw is taken from the shorter of q / -q, so a turn through "facing -Z" keeps its
  sign (HumanML3D's arcsin of the raw product flips it in those frames).

Shapes: joints [T, 22, 3] metres, Y up; features [T, 263]. Quaternions (w, x, y, z).
"""

from __future__ import annotations

import numpy as np

#: SMPL-22 parents (HumanML3D's t2m kinematic chain), names of the first 22 SMPL joints.
SMPL22_PARENTS = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19)
SMPL22_NAMES = ("pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2", "left_ankle",
                "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar", "right_collar", "head",
                "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist")
T2M_CHAIN = ((0, 2, 5, 8, 11), (0, 1, 4, 7, 10), (0, 3, 6, 9, 12, 15), (9, 14, 17, 19, 21), (9, 13, 16, 18, 20))
T2M_RAW_OFFSETS = np.array([[0, 0, 0], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, -1, 0], [0, 1, 0],
                            [0, -1, 0], [0, -1, 0], [0, 1, 0], [0, 0, 1], [0, 0, 1], [0, 1, 0], [1, 0, 0],
                            [-1, 0, 0], [0, 0, 1], [0, -1, 0], [0, -1, 0], [0, -1, 0], [0, -1, 0], [0, -1, 0],
                            [0, -1, 0]], dtype=np.float64)
FACE_JOINTS = (2, 1, 17, 16)  # r_hip, l_hip, r_shoulder, l_shoulder (HumanML3D face_joint_indx)
FOOT_L, FOOT_R = (7, 10), (8, 11)
LEG_BONES = (5, 8)  # l_idx1, l_idx2: the scale of uniform_skeleton is the ratio of these bone lengths
FEET_THRESHOLD = 0.002  # squared metres per frame (process_file(positions, 0.002))
FORWARD_SIGMA = 20.0  # frames, gaussian smoothing of the facing direction
N_FEATURES = 263


# ------------------------------------------------------------------ quaternions (w, x, y, z)
def qmul(q: np.ndarray, r: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = np.moveaxis(q, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(r, -1, 0)
    return np.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], axis=-1)


def qinv(q: np.ndarray) -> np.ndarray:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def qrot(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    qv = q[..., 1:]
    uv = np.cross(qv, v)
    uuv = np.cross(qv, uv)
    return v + 2.0 * (q[..., :1] * uv + uuv)


def qbetween(v0: np.ndarray, v1: np.ndarray) -> np.ndarray:
    """The rotation taking v0 to v1 (shortest arc), as HumanML3D's qbetween; opposite vectors get a
    half turn about an axis perpendicular to v0 instead of NaN."""
    v0, v1 = np.broadcast_arrays(np.asarray(v0, np.float64), np.asarray(v1, np.float64))
    shape = v0.shape
    v0, v1 = v0.reshape(-1, 3), v1.reshape(-1, 3)
    v = np.cross(v0, v1)
    w = np.sqrt((v0 ** 2).sum(-1, keepdims=True) * (v1 ** 2).sum(-1, keepdims=True)) + (v0 * v1).sum(-1, keepdims=True)
    q = np.concatenate([w, v], axis=-1)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    bad = n[..., 0] < 1e-12
    if np.any(bad):
        a = v0[bad]
        perp = np.cross(a, np.where(np.abs(a[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]]))
        perp /= np.maximum(np.linalg.norm(perp, axis=-1, keepdims=True), 1e-300)
        q[bad] = np.concatenate([np.zeros((len(perp), 1)), perp], axis=-1)
        n[bad] = 1.0
    return (q / n).reshape(shape[:-1] + (4,))


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    r, i, j, k = np.moveaxis(q, -1, 0)
    s = 2.0 / (q * q).sum(-1)
    m = np.stack([1 - s * (j * j + k * k), s * (i * j - k * r), s * (i * k + j * r),
                  s * (i * j + k * r), 1 - s * (i * i + k * k), s * (j * k - i * r),
                  s * (i * k - j * r), s * (j * k + i * r), 1 - s * (i * i + j * j)], axis=-1)
    return m.reshape(q.shape[:-1] + (3, 3))


def quat_to_cont6d(q: np.ndarray) -> np.ndarray:
    m = quat_to_matrix(q)
    return np.concatenate([m[..., 0], m[..., 1]], axis=-1)


# ------------------------------------------------------------------ HumanML3D's skeleton IK / FK
def _facing(joints: np.ndarray, smooth: bool) -> np.ndarray:
    """[T, 3] unit facing directions as Skeleton.inverse_kinematics_np computes them (its unpacking
    `l_hip, r_hip, sdr_r, sdr_l = face_joint_idx` makes the hip term left - right)."""
    a, b, sr, sl = FACE_JOINTS
    across = (joints[:, b] - joints[:, a]) + (joints[:, sr] - joints[:, sl])
    n = np.linalg.norm(across, axis=-1, keepdims=True)
    if np.any(n < 1e-9):  # hips as wide as shoulders: HumanML3D divides by zero; use process_file's sum
        alt = (joints[:, a] - joints[:, b]) + (joints[:, sr] - joints[:, sl])
        across = np.where(n < 1e-9, alt, across)
        n = np.linalg.norm(across, axis=-1, keepdims=True)
    across = across / n
    forward = np.cross(np.array([[0.0, 1.0, 0.0]]), across)
    if smooth:
        from scipy.ndimage import gaussian_filter1d

        forward = gaussian_filter1d(forward, FORWARD_SIGMA, axis=0, mode="nearest")
    return forward / np.linalg.norm(forward, axis=-1, keepdims=True)


def inverse_kinematics(joints: np.ndarray, smooth_forward: bool = True) -> np.ndarray:
    """[T, 22, 4] quaternion parameters of HumanML3D's Skeleton.inverse_kinematics_np: index 0 the
    root's facing (forward -> +Z), index c the rotation of the bone into joint c relative to the
    previous bone of its chain (the root facing for a chain's first bone)."""
    T = joints.shape[0]
    root = qbetween(_facing(joints, smooth_forward), np.array([[0.0, 0.0, 1.0]]).repeat(T, 0))
    quat = np.zeros(joints.shape[:-1] + (4,))
    quat[:, 0] = root
    for chain in T2M_CHAIN:
        R = root
        for a, b in zip(chain[:-1], chain[1:]):
            u = np.repeat(T2M_RAW_OFFSETS[b][None], T, 0)
            v = joints[:, b] - joints[:, a]
            v = v / np.linalg.norm(v, axis=-1, keepdims=True)
            r_loc = qmul(qinv(R), qbetween(u, v))
            quat[:, b] = r_loc
            R = qmul(R, r_loc)
    return quat


def forward_kinematics(quat: np.ndarray, root_pos: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """[T, 22, 3]: Skeleton.forward_kinematics_np with per-joint offsets [22, 3] (metres)."""
    joints = np.zeros(quat.shape[:-1] + (3,))
    joints[:, 0] = root_pos
    for chain in T2M_CHAIN:
        R = quat[:, 0]
        for a, b in zip(chain[:-1], chain[1:]):
            R = qmul(R, quat[:, b])
            joints[:, b] = qrot(R, np.broadcast_to(offsets[b], joints[:, b].shape)) + joints[:, a]
    return joints


def skeleton_offsets(frame: np.ndarray) -> np.ndarray:
    """[22, 3] offsets of one pose [22, 3]: raw direction x bone length (get_offsets_joints)."""
    lengths = np.linalg.norm(frame - frame[list((0,) + SMPL22_PARENTS[1:])], axis=-1)
    lengths[0] = 0.0
    return T2M_RAW_OFFSETS * lengths[:, None]


def uniform_skeleton(joints: np.ndarray, target_offsets: np.ndarray) -> np.ndarray:
    """HumanML3D's uniform_skeleton: IK on the source, FK on the target's bone lengths, root path
    scaled by the ratio of the lower-leg bones."""
    src = skeleton_offsets(joints[0])
    leg = lambda o: np.abs(o[LEG_BONES[0]]).max() + np.abs(o[LEG_BONES[1]]).max()  # noqa: E731
    scale = leg(target_offsets) / leg(src)
    quat = inverse_kinematics(joints, smooth_forward=False)
    return forward_kinematics(quat, joints[:, 0] * scale, target_offsets)


# ------------------------------------------------------------------ joints -> 263 features
def canonicalise(joints: np.ndarray, target_offsets: np.ndarray | None = None) -> np.ndarray:
    """process_file's placement: (uniform skeleton), floor at y = 0, root XZ at the origin at frame 0,
    frame 0 facing +Z (raw facing as HumanML3D, then the smoothed one, see the module docstring)."""
    j = np.array(joints, dtype=np.float64)
    if target_offsets is not None:
        j = uniform_skeleton(j, target_offsets)
    j[..., 1] -= j[..., 1].min()
    j = j - j[0, 0] * np.array([1.0, 0.0, 1.0])
    r_hip, l_hip, sdr_r, sdr_l = FACE_JOINTS
    across = (j[0, r_hip] - j[0, l_hip]) + (j[0, sdr_r] - j[0, sdr_l])
    fwd = np.cross([0.0, 1.0, 0.0], across / np.linalg.norm(across))
    j = qrot(qbetween(fwd / np.linalg.norm(fwd), np.array([0.0, 0.0, 1.0])), j)
    fwd0 = _facing(j, smooth=True)[0]  # what recover_from_ric takes as +Z
    return qrot(qbetween(fwd0, np.array([0.0, 0.0, 1.0])), j)


def features_from_joints(joints: np.ndarray, keep_frames: bool = True) -> np.ndarray:
    """[T, 263] features of processed joints [T, 22, 3] m (canonicalise first). HumanML3D's features
    have one row fewer than the joints (velocities need a next frame); keep_frames=True repeats the
    last pose once so that T frames come back (its velocities are zero)."""
    pos = np.array(joints, dtype=np.float64)
    if keep_frames:
        pos = np.concatenate([pos, pos[-1:]], axis=0)
    global_pos = pos.copy()
    T = pos.shape[0]

    def contacts(ids: tuple[int, int]) -> np.ndarray:
        d = ((pos[1:, list(ids)] - pos[:-1, list(ids)]) ** 2).sum(-1)
        return (d < FEET_THRESHOLD).astype(np.float64)

    feet_l, feet_r = contacts(FOOT_L), contacts(FOOT_R)
    quat = inverse_kinematics(pos, smooth_forward=True)
    cont6d = quat_to_cont6d(quat)
    r_rot = quat[:, 0].copy()
    velocity = qrot(r_rot[1:], pos[1:, 0] - pos[:-1, 0])
    r_vel = qmul(r_rot[1:], qinv(r_rot[:-1]))
    r_vel = np.where(r_vel[:, :1] < 0, -r_vel, r_vel)  # the shorter arc (module docstring)
    local = pos.copy()
    local[..., 0] -= local[:, 0:1, 0]
    local[..., 2] -= local[:, 0:1, 2]
    local = qrot(np.repeat(r_rot[:, None], 22, axis=1), local)
    root_y = local[:, 0, 1:2]
    root = np.concatenate([np.arcsin(np.clip(r_vel[:, 2:3], -1, 1)), velocity[:, [0, 2]], root_y[:-1]], axis=-1)
    rot = cont6d[:, 1:].reshape(T, -1)
    ric = local[:, 1:].reshape(T, -1)
    vel = qrot(np.repeat(r_rot[:-1, None], 22, axis=1), global_pos[1:] - global_pos[:-1]).reshape(T - 1, -1)
    return np.concatenate([root, ric[:-1], rot[:-1], vel, feet_l, feet_r], axis=-1)


# ------------------------------------------------------------------ 263 features -> joints
def recover_root(data: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """recover_root_rot_pos: (root yaw quaternions [T, 4], root positions [T, 3])."""
    ang = np.zeros(data.shape[:-1])
    ang[1:] = data[:-1, 0]
    ang = np.cumsum(ang)
    q = np.zeros(data.shape[:-1] + (4,))
    q[:, 0], q[:, 2] = np.cos(ang), np.sin(ang)
    pos = np.zeros(data.shape[:-1] + (3,))
    pos[1:, [0, 2]] = data[:-1, 1:3]
    pos = np.cumsum(qrot(qinv(q), pos), axis=0)
    pos[:, 1] = data[:, 3]
    return q, pos


def recover_from_ric(data: np.ndarray, joints_num: int = 22) -> np.ndarray:
    """[T, joints_num, 3] metres from [T, D] features, as HumanML3D's recover_from_ric."""
    q, root = recover_root(data)
    pos = data[:, 4:(joints_num - 1) * 3 + 4].reshape(len(data), joints_num - 1, 3)
    pos = qrot(np.repeat(qinv(q)[:, None], joints_num - 1, axis=1), pos)
    pos[..., 0] += root[:, None, 0]
    pos[..., 2] += root[:, None, 2]
    return np.concatenate([root[:, None], pos], axis=1)
