"""Is a motion standing on the floor (y = 0)? The check behind the warnings on pages and in run.json.

Pages render the floor at y = 0 and never move it, so a motion that sinks into the floor or floats
above it shows as such; this module puts a number and a warning on it.

Measure: on contact frames (any of the four foot-contact columns set; all frames when the motion
has no contact frames, e.g. a floating one whose contacts were never detected), the lowest of the
foot joints (L/R ankle and toe joints; every joint when the skeleton has no foot roles), and its
median over those frames: `offset_cm`. Joint centres sit above the sole, by an amount that depends
on the skeleton: a Bandai toe joint stands about 4 cm above the floor, a Mixamo toe joint about
0 cm, ankles higher. So the tolerance is asymmetric: a motion is flagged as *under the floor* when
offset_cm < FLOOR_BELOW_CM (-1 cm) and as *above the floor* when offset_cm > FLOOR_ABOVE_CM (10 cm).
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

FLOOR_BELOW_CM = -1.0
FLOOR_ABOVE_CM = 10.0


def floor_check(positions: np.ndarray, contacts: np.ndarray | None = None,
                foot_joints: Sequence[int] | None = None) -> dict[str, Any]:
    """{"offset_cm", "frames" (how many were measured), "on": "contact frames" | "all frames",
    "status": "ok" | "below" | "above", "warning": text or None} for positions [T, J, 3] cm, Y up."""
    p = np.asarray(positions, dtype=np.float64)
    lowest = lowest_foot(p, foot_joints if foot_joints is not None and len(foot_joints) else range(p.shape[1]))  # [T]
    on = "all frames"
    if contacts is not None and len(contacts) == len(p):
        c = np.asarray(contacts, bool).reshape(len(p), -1).any(axis=1)
        if c.any():
            lowest, on = lowest[c], "contact frames"
    offset = float(np.median(lowest))
    status, warning = "ok", None
    if offset < FLOOR_BELOW_CM:
        status = "below"
        warning = f"feet {-offset:.1f} cm under the floor (median lowest foot joint on {on}: {offset:.1f} cm)"
    elif offset > FLOOR_ABOVE_CM:
        status = "above"
        warning = f"feet {offset:.1f} cm above the floor (median lowest foot joint on {on}: {offset:.1f} cm)"
    return {"offset_cm": round(offset, 2), "frames": int(len(lowest)), "on": on, "status": status,
            "warning": warning, "tolerance_cm": [FLOOR_BELOW_CM, FLOOR_ABOVE_CM]}


#: how much the floor correction of `keep_source_floor` is smoothed (s): about one step, so that it
#: follows a crouch or a stair but never jitters the root on a single frame
FLOOR_SMOOTH_S = 0.5


def lowest_foot(positions: np.ndarray, foot_joints: Sequence[int]) -> np.ndarray:
    """[T] height (cm) of the lowest of `foot_joints` per frame of positions [T, J, 3] (Y up)."""
    return np.asarray(positions, np.float64)[:, list(foot_joints), 1].min(axis=1)


def floor_correction(source_low: np.ndarray, out_low: np.ndarray, contacts: np.ndarray | None, scale: float,
                     fps: float, smooth_s: float = FLOOR_SMOOTH_S) -> np.ndarray:
    """[T] vertical root shift (cm) that puts the output's lowest foot joint where the source's is,
    times `scale` (the hip-height ratio that Copy scales the root by), on the source's contact frames
    ([T] or [T, C] bool; every frame when there are none); linearly interpolated across the frames
    between contacts (flight, a swing), then a centred moving average of `smooth_s` seconds.

    Why: copying rotations onto other legs moves the feet off the floor (Mixamo's Goblin_m: +5 cm,
    BigVegas: -5 cm), while Mixamo's own retargeter keeps them where the source's feet are."""
    from flowcore.motion.postprocess import moving_average

    d = scale * np.asarray(source_low, np.float64) - np.asarray(out_low, np.float64)  # [T] cm
    c = np.zeros(len(d), bool) if contacts is None else np.asarray(contacts, bool).reshape(len(d), -1).any(axis=1)
    if not c.any():
        c[:] = True
    t = np.arange(len(d))
    d = np.interp(t, t[c], d[c])
    window = 2 * int(round(smooth_s * fps / 2)) + 1
    return moving_average(d[:, None], window)[:, 0]
