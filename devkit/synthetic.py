"""A procedural walking figure (forward kinematics of a 22-joint Mixamo-core skeleton) for tests,
golden images, benchmarks and demos that must run without the shared mocap data.

Units: cm, seconds; Y up; the figure faces +Z (its left side is +X). The gait is a plausible
sinusoidal walk, not physically exact (feet may slide a little).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from renderer.scene import Character

JOINT_NAMES = (
    "Hips", "Spine", "Spine1", "Spine2", "Neck", "Head",
    "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand",
    "RightShoulder", "RightArm", "RightForeArm", "RightHand",
    "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase",
    "RightUpLeg", "RightLeg", "RightFoot", "RightToeBase",
)
PARENTS = (-1, 0, 1, 2, 3, 4, 3, 6, 7, 8, 3, 10, 11, 12, 0, 14, 15, 16, 0, 18, 19, 20)
OFFSETS = np.array([
    [0, 95, 0], [0, 10, 0], [0, 12, 0], [0, 12, 0], [0, 16, 0], [0, 10, 0],
    [3, 12, 0], [14, 0, 0], [27, 0, 0], [24, 0, 0],
    [-3, 12, 0], [-14, 0, 0], [-27, 0, 0], [-24, 0, 0],
    [9, -5, 0], [0, -42, 0], [0, -41, 0], [0, -6, 12],
    [-9, -5, 0], [0, -42, 0], [0, -41, 0], [0, -6, 12],
], dtype=np.float64)
LEFT_ANKLE, LEFT_TOE, RIGHT_ANKLE, RIGHT_TOE = 16, 17, 20, 21


def _rx(a: np.ndarray) -> np.ndarray:
    return Rotation.from_euler("x", np.asarray(a, dtype=np.float64).reshape(-1, 1)).as_matrix()


def _ry(a: np.ndarray) -> np.ndarray:
    return Rotation.from_euler("y", np.asarray(a, dtype=np.float64).reshape(-1, 1)).as_matrix()


def _rz(a: np.ndarray) -> np.ndarray:
    return Rotation.from_euler("z", np.asarray(a, dtype=np.float64).reshape(-1, 1)).as_matrix()


def forward_kinematics(local: np.ndarray, root: np.ndarray, offsets: np.ndarray = OFFSETS,
                       parents: tuple[int, ...] = PARENTS) -> tuple[np.ndarray, np.ndarray]:
    """local [T, J, 3, 3], root [T, 3] -> (global rotations [T, J, 3, 3], positions [T, J, 3])."""
    T, J = local.shape[:2]
    G = np.empty_like(local)
    P = np.empty((T, J, 3))
    for j, p in enumerate(parents):
        if p < 0:
            G[:, j] = local[:, j]
            P[:, j] = root
        else:
            G[:, j] = G[:, p] @ local[:, j]
            P[:, j] = P[:, p] + np.einsum("tij,j->ti", G[:, p], offsets[j])
    return G, P


def walk(n_frames: int = 90, fps: float = 30.0, speed: float = 110.0, in_place: bool = False,
         turn_deg_per_s: float = 0.0, cadence_hz: float = 0.9, phase: float = 0.0) -> dict:
    """Arrays of a walking figure: positions [T, 22, 3], rotations [T, 22, 3, 3] (global, relative
    to the T-pose), rest_positions [22, 3], parents, joint_names, fps and contacts [T, 4]
    (L heel, L toe, R heel, R toe) with contact_joints."""
    t = np.arange(n_frames) / fps
    ph = 2 * math.pi * cadence_hz * t + phase
    J = len(PARENTS)
    L = np.broadcast_to(np.eye(3), (n_frames, J, 3, 3)).copy()
    deg = math.radians
    hip_l = deg(24) * np.sin(ph)
    hip_r = deg(24) * np.sin(ph + math.pi)
    knee_l = deg(8) + deg(38) * np.clip(np.sin(ph - 0.9 * math.pi / 2), 0, None) ** 1.5
    knee_r = deg(8) + deg(38) * np.clip(np.sin(ph + math.pi - 0.9 * math.pi / 2), 0, None) ** 1.5
    L[:, 14] = _rx(-hip_l)
    L[:, 18] = _rx(-hip_r)
    L[:, 15] = _rx(knee_l)
    L[:, 19] = _rx(knee_r)
    L[:, 16] = _rx(-(knee_l - hip_l) * 0.35)
    L[:, 20] = _rx(-(knee_r - hip_r) * 0.35)
    arm_l = deg(18) * np.sin(ph)
    arm_r = deg(18) * np.sin(ph + math.pi)
    L[:, 7] = _rx(arm_l) @ _rz(np.full(n_frames, deg(-78)))
    L[:, 11] = _rx(arm_r) @ _rz(np.full(n_frames, deg(78)))
    L[:, 8] = _ry(-(deg(18) + deg(10) * np.sin(ph + math.pi / 2)))
    L[:, 12] = _ry(deg(18) + deg(10) * np.sin(ph - math.pi / 2))
    L[:, 1] = _ry(deg(4) * np.sin(ph))
    L[:, 4] = _rx(np.full(n_frames, deg(4)))
    heading = np.radians(turn_deg_per_s) * t
    L[:, 0] = _ry(heading) @ _ry(-deg(5) * np.sin(ph))
    fwd = np.stack([np.sin(heading), np.zeros(n_frames), np.cos(heading)], axis=1)
    step = np.concatenate([[0.0], np.full(n_frames - 1, speed / fps)]) if n_frames > 1 else np.zeros(1)
    root = np.cumsum(fwd * step[:, None], axis=0) * (0.0 if in_place else 1.0)
    root[:, 1] = OFFSETS[0, 1] - 3.0 + 1.5 * np.cos(2 * ph)
    G, P = forward_kinematics(L, root)
    P[..., 1] -= min(0.0, float(P[..., 1].min()) - 1.0)  # keep the toes at or above the floor
    _, rest = forward_kinematics(np.broadcast_to(np.eye(3), (1, J, 3, 3)).copy(), OFFSETS[:1])
    cj = np.array([LEFT_ANKLE, LEFT_TOE, RIGHT_ANKLE, RIGHT_TOE])
    h = P[:, cj, 1]
    v = np.zeros_like(h)
    v[1:] = np.linalg.norm(np.diff(P[:, cj][..., [0, 2]], axis=0), axis=-1) * fps
    contacts = (h < np.array([10.0, 4.0, 10.0, 4.0])) & (v < 0.8 * speed + 25.0)
    return {"positions": P, "rotations": G, "rest_positions": rest[0], "parents": np.array(PARENTS),
            "joint_names": list(JOINT_NAMES), "fps": float(fps), "contacts": contacts, "contact_joints": cj}


def walking_character(label: str = "synthetic walk", **kwargs: object) -> Character:
    """`walk(**kwargs)` wrapped as a Character (with rotations, rest pose and contacts)."""
    d = walk(**kwargs)  # type: ignore[arg-type]
    return Character(positions=d["positions"], parents=d["parents"], fps=d["fps"], joint_names=d["joint_names"],
                     rotations=d["rotations"], rest_positions=d["rest_positions"], contacts=d["contacts"],
                     contact_joints=d["contact_joints"], label=label)


def tpose(n_frames: int = 1) -> dict:
    """The T-pose (identity rotations) standing at the origin, facing +Z."""
    J = len(PARENTS)
    L = np.broadcast_to(np.eye(3), (n_frames, J, 3, 3)).copy()
    G, P = forward_kinematics(L, np.tile(OFFSETS[0], (n_frames, 1)))
    P[..., 1] -= float(P[..., 1].min()) - 1.0
    return {"positions": P, "rotations": G, "rest_positions": P[0].copy(), "parents": np.array(PARENTS),
            "joint_names": list(JOINT_NAMES), "fps": 30.0}
