"""Skeleton augmentation for training: the same motion on random bodies.

Why: the data holds six distinct skeletons, so the skeleton condition S barely varies and the model
cannot learn what S changes. Augmentation puts a training window on a randomly re-proportioned copy of
its skeleton: the local rotations are kept (as the Copy baseline keeps them), joint positions follow by
FK, and the root translation is scaled by the hip-height ratio (as Copy scales it), so the augmented
window is exactly what Copy would deliver on that body. Mixamo's real multi-character pairs stay in
the data as the supervision for what retargeting does beyond Copy.

Scalings (drawn per window, log-uniform):
- per bone type, the same factor on the left and right side (bodies are symmetric): thigh, shin, foot,
  hip width, upper arm, forearm, clavicle, shoulder, spine, neck, head; range `limb` (e.g. 0.8-1.25);
- global, range `global_` (child to giant). In the scaled-v2 representation every length is in units
  of the character's own hip height, so a global scaling leaves the features unchanged (tested); it is
  drawn anyway so that the augmentation stays right for a representation in absolute units.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from flowcore.motion.skeleton import Skeleton

_SIDE = re.compile(r"^(Left|Right)")


@dataclass(frozen=True)
class SkeletonAugment:
    """p: probability that a window is augmented; limb / global_: (low, high) scale factors."""

    p: float = 0.5
    limb: tuple[float, float] = (0.8, 1.25)
    global_: tuple[float, float] = (0.5, 1.5)


def bone_type(joint_name: str) -> str:
    """The bone that ends at `joint_name`, side removed ('LeftForeArm' -> 'ForeArm' = the upper arm)."""
    return _SIDE.sub("", joint_name)


def _log_uniform(rng: np.random.Generator, lo: float, hi: float, size: int | None = None) -> np.ndarray:
    return np.exp(rng.uniform(np.log(lo), np.log(hi), size))


def random_offsets(skeleton: "Skeleton", rng: np.random.Generator, aug: SkeletonAugment) -> np.ndarray:
    """[J, 3] cm: the skeleton's T-pose offsets with one random factor per bone type (both sides)
    times one global factor."""
    types = sorted({bone_type(n) for n in skeleton.joint_names})
    limb = dict(zip(types, _log_uniform(rng, *aug.limb, size=len(types))))
    g = float(_log_uniform(rng, *aug.global_))
    f = np.array([limb[bone_type(n)] for n in skeleton.joint_names]) * g
    return np.asarray(skeleton.offsets, np.float64) * f[:, None]


def augment_features(x: np.ndarray, skeleton: "Skeleton", offsets: np.ndarray, fps: float = 30.0
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Re-express feature frames on another body.

    x: [T, D] raw (not normalised) features of a motion on `skeleton` (T >= 2); offsets: [J, 3] cm of
    the new body (same topology). Returns (x' [T-1, D] float32, S' [12J] float32): the features and the
    skeleton condition of the same rotations on the new body, root translation scaled by the hip-height
    ratio (the Copy baseline). One frame is lost to the forward differences of the encoding.
    """
    from flowcore.model.features import FeatureLayout, decode_ret_fk, encode, skeleton_condition
    from flowcore.motion.motion import Motion

    J = skeleton.num_joints
    lay = FeatureLayout(J)
    motion = decode_ret_fk(x[:, lay.D_gen:], skeleton, fps=fps, x_gen=x[:, :lay.D_gen])
    body = skeleton.with_offsets(offsets, name=f"{skeleton.name}+aug")
    ratio = body.hip_height() / skeleton.hip_height()
    moved = Motion(skeleton=body, local_rot=motion.local_rot, root_pos=motion.root_pos * ratio, fps=fps)
    return encode(moved), skeleton_condition(body)
