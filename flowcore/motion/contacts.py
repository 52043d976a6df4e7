"""Foot contact labels (left heel, left toe, right heel, right toe) from joint heights and speeds.

A foot joint is in contact when it is both close to the floor and nearly still, as in SnapMoGen /
HumanML3D, but with thresholds that scale with the character's height (so a child and a giant get
the same labels for the same motion) and a floor estimated from the clip itself:

* heel = the ankle joint, toe = the toe joint (roles `*_ankle`, `*_toe`);
* each joint's height is measured above the floor and relative to its own standing height: a toe
  joint stands at the floor level, an ankle stands `rest_lift` above it, the vertical ankle-to-toe
  distance of the T-pose (whose feet keep their natural standing pitch);
* the floor is a robust low percentile of those heights over the clip (not y = 0: generated or
  retargeted clips may float or sink a little);
* speed is the central-difference speed of the joint, in cm/s.
"""

from __future__ import annotations

import numpy as np

from flowcore.motion.skeleton import Skeleton

# Column order of every contacts array: flowcore.motion.skeleton.CONTACT_ROLES (Skeleton.contact_joints()).
#: Height threshold above the joint's standing height, as a fraction of character height.
HEIGHT_FRACTION = 0.03
#: Speed threshold, as a fraction of character height per second.
SPEED_FRACTION = 0.5
#: Percentile of standing-relative foot heights taken as the floor.
FLOOR_PERCENTILE = 2.0


def rest_lift(skeleton: Skeleton) -> np.ndarray:
    """[4] standing height (cm) of each contact joint above the floor level of the toes, from the
    T-pose: ankles stand as high above the toe joint as in the T-pose, toes at zero."""
    rp = skeleton.rest_positions()
    lift = np.zeros(4)
    for side, k in (("left", 0), ("right", 2)):
        lift[k] = max(0.0, rp[skeleton.index(f"{side}_ankle"), 1] - rp[skeleton.index(f"{side}_toe"), 1])
    return lift


def foot_contacts(positions: np.ndarray, skeleton: Skeleton, fps: float,
                  height_fraction: float = HEIGHT_FRACTION, speed_fraction: float = SPEED_FRACTION,
                  floor: float | None = None) -> np.ndarray:
    """positions [T, J, 3] world cm (Y up) -> contacts [T, 4] bool (L heel, L toe, R heel, R toe).

    Contact = (height above the standing height < height_fraction * H) and
    (speed < speed_fraction * H per second), with H = skeleton.height(). `floor` (cm) overrides the
    estimated floor height. Requires the roles left/right_ankle and left/right_toe."""
    positions = np.asarray(positions, dtype=np.float64)
    T = positions.shape[0]
    if T == 0:
        return np.zeros((0, 4), dtype=bool)
    idx = skeleton.contact_joints()
    feet = positions[:, idx]  # [T, 4, 3]
    H = max(skeleton.height(), 1e-6)
    rel = feet[..., 1] - rest_lift(skeleton)[None]  # height of the floor each joint implies
    if floor is None:
        floor = float(np.percentile(rel, FLOOR_PERCENTILE))
    height = rel - floor
    if T > 1:
        vel = np.gradient(feet, axis=0) * float(fps)  # central differences, one-sided at the ends
        speed = np.linalg.norm(vel, axis=-1)
    else:
        speed = np.zeros((T, 4))
    return (height < height_fraction * H) & (speed < speed_fraction * H)
