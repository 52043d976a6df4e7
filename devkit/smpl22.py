"""A synthetic SMPL-22 body for tests and benchmarks of the HumanML3D-family readers: a rest pose,
SMPL's forward kinematics and a seeded walking, turning clip, in the formats' own units (metres,
Y up, facing +Z, left = +X; SMPL-22 joint order).
"""

from __future__ import annotations

import numpy as np

from flowcore.motion.formats import hml_math as H

#: An SMPL-like rest pose (metres, Y up, facing +Z, left = +X), SMPL-22 order; offsets = J - J[parent].
REST = np.array([
    [0.0, 0.93, 0.0], [0.06, 0.84, 0.0], [-0.06, 0.84, 0.0], [0.0, 1.04, -0.02], [0.10, 0.46, 0.0],
    [-0.10, 0.46, 0.0], [0.0, 1.18, 0.0], [0.09, 0.06, -0.04], [-0.09, 0.06, -0.04], [0.0, 1.23, 0.0],
    [0.12, 0.0, 0.08], [-0.12, 0.0, 0.08], [0.0, 1.45, -0.01], [0.08, 1.36, 0.0], [-0.08, 1.36, 0.0],
    [0.0, 1.53, 0.05], [0.19, 1.38, -0.01], [-0.19, 1.38, -0.01], [0.45, 1.36, -0.03], [-0.45, 1.36, -0.03],
    [0.70, 1.36, -0.01], [-0.70, 1.36, -0.01]])
REST_OFFSETS = REST - REST[[0, *H.SMPL22_PARENTS[1:]]]
REST_OFFSETS[0] = 0.0


def axis_angle_quat(axis_angle: np.ndarray) -> np.ndarray:
    ang = np.linalg.norm(axis_angle, axis=-1, keepdims=True)
    axis = axis_angle / np.maximum(ang, 1e-12)
    return np.concatenate([np.cos(ang / 2), axis * np.sin(ang / 2)], axis=-1)


def smpl_fk(q: np.ndarray, root: np.ndarray) -> np.ndarray:
    """SMPL's forward kinematics: a joint sits at its parent plus the parent's global rotation applied to
    its rest offset (so the pelvis and the top of the spine move as rigid bodies)."""
    T = q.shape[0]
    glob = np.zeros((T, 22, 4))
    j = np.zeros((T, 22, 3))
    glob[:, 0], j[:, 0] = q[:, 0], root
    for c in range(1, 22):
        p = H.SMPL22_PARENTS[c]
        glob[:, c] = H.qmul(glob[:, p], q[:, c])
        j[:, c] = j[:, p] + H.qrot(glob[:, p], np.broadcast_to(REST_OFFSETS[c], (T, 3)))
    return j


def smpl_clip(T: int = 60, seed: int = 0, fps: float = 20.0, still: tuple[int, ...] = ()) -> np.ndarray:
    """[T, 22, 3] metres: a walking, turning body by FK of seeded smooth local rotations (rigid bones);
    the joints in `still` keep their rest rotation."""
    rng = np.random.default_rng(seed)
    t = np.arange(T)[:, None] / fps
    amp = rng.uniform(0.1, 0.45, size=(22, 3))
    freq = rng.uniform(0.5, 1.5, size=(22, 3))
    phase = rng.uniform(0, 2 * np.pi, size=(22, 3))
    aa = amp[None] * np.sin(2 * np.pi * freq[None] * t[:, :, None] + phase[None])  # [T, 22, 3]
    yaw = 0.4 * t[:, 0] + 0.3 * np.sin(t[:, 0])  # the body turns while it walks
    aa[:, list(still)] = 0.0
    aa[:, 0] = 0.0
    aa[:, 0, 1] = yaw
    q = axis_angle_quat(aa)
    heading = np.stack([np.sin(yaw), np.zeros(T), np.cos(yaw)], axis=-1)
    root = np.cumsum(heading * 1.2 / fps, axis=0) + np.array([0.3, 0.93, -0.2])
    root[:, 1] += 0.03 * np.sin(2 * np.pi * 2 * t[:, 0])
    j = smpl_fk(q, root)
    j[..., 1] -= j[..., 1].min() - 0.01  # above the floor
    return j
