"""An independent judge of generated motion (issue 12): hand-made, interpretable features of world-frame
joint positions and classifiers fitted on REAL Bandai-2 takes only.

Why a second judge: the learned evaluator (flowcore.evaluation.evaluator) embeds the same x_gen features the
model is trained to produce, so what the model gets wrong in ways those features do not weigh
(turning, the floor, skating feet) can pass it. This judge never sees our features or our model:

* `motion_features(positions, skeleton, fps)` -> FEATURE_NAMES (46 numbers) from joint positions
  [T, J, 3] in cm, Y up, at the clip's fps; joints are found by role (flowcore.motion.skeleton: pelvis,
  neck, head, left/right arm, elbow, wrist, hip, knee, ankle, toe), so any skeleton with those roles
  works. Every feature is invariant to where the clip stands on the floor plane and which way it
  faces; heights are measured above the clip's own lowest foot level (so a clip that sinks or floats
  is judged on its motion; the floor itself is judged by `plausibility`).
* `Judge.fit(X, content, style)`: z-scored features (log for the acceleration / jerk magnitudes),
  a k-nearest-neighbour vote (k = 5, Euclidean) and a multinomial logistic regression (L2, C = 1,
  L-BFGS), one pair per task (content: 10 classes, style: 7). scikit-learn is not a dependency of
  flowreel (nor installed in its venv), so both are small numpy / scipy implementations here.
  `Judge.loo` gives the ceiling on the fitting takes: kNN leave-one-out (exact), logistic 10-fold
  cross-validation (exact leave-one-out would be one L-BFGS fit per take).
* `plausibility(positions, skeleton, fps)`: physical checks with the REAL floor y = 0 as given (no
  re-flooring): lowest foot-joint height, frames with a foot joint below y = 0, mean joint
  acceleration, and foot skate = horizontal speed of a foot joint on its contact frames. Contacts are
  flowcore.motion.contacts.foot_contacts (near the floor and slower than half a body height per second) on
  the clip's own floor estimate, so skating is measured apart from sinking; the secondary
  `skate_real_level` puts the contact level where real capture's foot joints stand above y = 0
  (a foot-joint centre is never at y = 0: real toes stand ~4 cm above it, so contacts "at y = 0"
  would find none in real takes).

Conventions. Facing (yaw) per frame is the horizontal forward direction perpendicular to the mean of
the hip and shoulder axes (right -> left), forward = across x up; yaw = atan2(forward_x, forward_z),
so with Y up a positive yaw change is counter-clockwise seen from above = a LEFT turn for a character
that faces +Z with its left side at +X (flowcore.motion.skeleton's convention). `turn_deg` = the unwrapped
facing change from the first to the last frame (lines fitted to the first / last 0.25 s; signed,
degrees, left > 0).

`evaluate_judge` (the `flowreel eval judge` command) fits the judge on the train-split Bandai takes of
a data cache and scores real held-out takes, the model's generations (`flowcore.model.api.generate` at
`flowreel generate`'s defaults, one clip per content x style label with the label's canonical
phrasing) and nearest-neighbour retrieval of training clips (flowcore.evaluation.generation's rule).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from flowcore.base.errors import InputError
from flowcore.motion.skeleton import Skeleton

UP = np.array([0.0, 1.0, 0.0])
TURN_END_SECONDS = 0.25  # turn_deg: a line is fitted to the facing over this long at each end
CONTACT_SMOOTH = 5  # frames of the majority filter on foot contacts (step counting)
SKATE_THRESHOLD = 20.0  # cm/s
TURN_THRESHOLD = 45.0  # degrees, "turns the asked way"
LOCOMOTION = ("walk", "walk-turn-left", "walk-turn-right", "run")
TURN_CONTENTS = {"walk-turn-left": +1, "walk-turn-right": -1}
KNN_K = 5
LOGISTIC_C = 1.0

FEATURE_NAMES: tuple[str, ...] = (
    # root / path (cm, cm/s)
    "root_speed_mean", "root_speed_std", "root_speed_p95", "net_speed", "straightness",
    "forward_rate", "lateral_rate", "root_height", "root_height_ratio", "root_height_std", "root_vspeed_mean",
    # turning (degrees, deg/s)
    "turn_deg", "turn_abs_deg", "yaw_rate_p95",
    # posture (degrees)
    "lean_forward_mean", "lean_forward_std", "lean_side_mean",
    # feet
    "step_frequency", "contact_share", "double_support_share", "flight_share", "ankle_speed_mean", "foot_lift",
    "stride_length",
    # arms (cm relative to the head / pelvis / shoulder, cm/s)
    "left_wrist_height", "right_wrist_height", "left_above_head", "right_above_head",
    "left_wrist_speed", "right_wrist_speed", "left_arm_swing", "right_arm_swing",
    "left_wrist_lateral_speed", "right_wrist_lateral_speed", "wrist_spread",
    "left_elbow_height", "right_elbow_height", "wrist_height_asymmetry", "wrist_speed_asymmetry",
    # whole body dynamics
    "log_acceleration", "log_jerk", "body_speed_mean", "head_height", "head_bob", "knee_angle_mean",
    "knee_angle_p5",
)
FEATURE_DOC = {
    "root_speed_mean": "horizontal pelvis speed, mean (cm/s)",
    "root_speed_std": "horizontal pelvis speed, std over frames (cm/s)",
    "root_speed_p95": "horizontal pelvis speed, 95th percentile (cm/s)",
    "net_speed": "straight-line pelvis displacement first -> last frame / duration (cm/s)",
    "straightness": "net displacement / path length (1 = straight)",
    "forward_rate": "displacement along the initial facing / duration (cm/s)",
    "lateral_rate": "displacement to the initial left (+) / right (-) / duration (cm/s): lateral drift",
    "root_height": "pelvis height above the clip's foot level, mean (cm)",
    "root_height_ratio": "root_height / T-pose hip height",
    "root_height_std": "pelvis height, std (cm)",
    "root_vspeed_mean": "vertical pelvis speed |vy|, mean (cm/s)",
    "turn_deg": "total facing change, signed (deg, left = counter-clockwise from above > 0)",
    "turn_abs_deg": "|turn_deg|",
    "yaw_rate_p95": "|facing rate|, 95th percentile (deg/s, 0.2-s smoothed)",
    "lean_forward_mean": "pelvis -> neck angle from vertical towards the facing, mean (deg)",
    "lean_forward_std": "forward lean, std (deg)",
    "lean_side_mean": "pelvis -> neck angle from vertical towards the left (+), mean (deg)",
    "step_frequency": "foot-contact onsets of both feet / duration (steps/s)",
    "contact_share": "frames with a foot in contact (own-floor contacts)",
    "double_support_share": "frames with both feet in contact",
    "flight_share": "frames with no foot in contact",
    "ankle_speed_mean": "ankle speed, mean of both (cm/s)",
    "foot_lift": "ankle height above the foot level, 95th percentile (cm)",
    "stride_length": "pelvis path length / steps (cm; 0 without steps)",
    "left_wrist_height": "left wrist height minus head height, 90th percentile (cm)",
    "right_wrist_height": "right wrist height minus head height, 90th percentile (cm)",
    "left_above_head": "share of frames with the left wrist above the head joint",
    "right_above_head": "share of frames with the right wrist above the head joint",
    "left_wrist_speed": "left wrist speed relative to the pelvis, mean (cm/s)",
    "right_wrist_speed": "right wrist speed relative to the pelvis, mean (cm/s)",
    "left_arm_swing": "std of the left wrist's forward offset from the pelvis, body frame (cm)",
    "right_arm_swing": "std of the right wrist's forward offset from the pelvis, body frame (cm)",
    "left_wrist_lateral_speed": "|sideways velocity| of the left wrist relative to its elbow, body frame (cm/s)",
    "right_wrist_lateral_speed": "|sideways velocity| of the right wrist relative to its elbow, body frame (cm/s)",
    "wrist_spread": "horizontal wrist-to-wrist distance, mean (cm)",
    "left_elbow_height": "left elbow height minus left shoulder (upper-arm joint) height, mean (cm)",
    "right_elbow_height": "right elbow height minus right shoulder (upper-arm joint) height, mean (cm)",
    "wrist_height_asymmetry": "left_wrist_height - right_wrist_height (cm)",
    "wrist_speed_asymmetry": "(left - right) / (left + right) wrist speed",
    "log_acceleration": "log(1 + mean joint acceleration in cm/s^2)",
    "log_jerk": "log(1 + mean joint jerk in cm/s^3)",
    "body_speed_mean": "joint speed relative to the pelvis, mean over joints (cm/s)",
    "head_height": "head height above the clip's foot level, mean (cm)",
    "head_bob": "head height, std (cm)",
    "knee_angle_mean": "hip-knee-ankle angle, mean of both (deg, 180 = straight)",
    "knee_angle_p5": "hip-knee-ankle angle, 5th percentile (deg)",
}


# ============================================================================== geometry helpers


def _need(skeleton: Skeleton, roles: Iterable[str]) -> None:
    missing = [r for r in roles if not skeleton.has(r)]
    if missing:
        raise InputError(f"the judge needs joints with the roles {missing} on skeleton {skeleton.name!r} "
                         "(flowcore.motion.skeleton roles)")


JUDGE_ROLES = ("pelvis", "head", "left_arm", "right_arm", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
               "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle", "left_toe",
               "right_toe")


def _velocity(x: np.ndarray, fps: float) -> np.ndarray:
    """Central differences along axis 0 (one-sided at the ends), per second."""
    if x.shape[0] < 2:
        return np.zeros_like(x)
    return np.gradient(x, axis=0) * float(fps)


def _moving_average(x: np.ndarray, n: int) -> np.ndarray:
    """Centred moving average along axis 0, window n (odd), edges by shorter windows."""
    n = int(n) | 1
    if n <= 1 or x.shape[0] < 3:
        return x.copy()
    k = n // 2
    pad = np.concatenate([np.repeat(x[:1], k, 0), x, np.repeat(x[-1:], k, 0)])
    c = np.cumsum(np.concatenate([np.zeros_like(x[:1]), pad]), axis=0)
    out = (c[n:] - c[:-n]) / n
    # shorter windows at the edges: exact means of the available frames
    for i in range(min(k, x.shape[0])):
        out[i] = x[: i + k + 1].mean(0)
        out[-1 - i] = x[-(i + k + 1):].mean(0)
    return out


def facing(positions: np.ndarray, skeleton: Skeleton) -> tuple[np.ndarray, np.ndarray]:
    """(yaw [T] radians, unwrapped; across [T, 3] unit horizontal right -> left axis).

    across = mean of the unit hip axis and the unit shoulder (upper-arm joint) axis, right -> left,
    projected on the floor; forward = across x up; yaw = atan2(forward_x, forward_z) (positive =
    counter-clockwise seen from above, Y up)."""
    P = np.asarray(positions, np.float64)
    li, ri = skeleton.index("left_hip"), skeleton.index("right_hip")
    ls, rs = skeleton.index("left_arm"), skeleton.index("right_arm")

    def unit(v: np.ndarray) -> np.ndarray:
        v = v.copy()
        v[..., 1] = 0.0
        return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-9)

    across = unit(unit(P[:, li] - P[:, ri]) + unit(P[:, ls] - P[:, rs]))
    fwd = np.cross(across, UP)  # (-a_z, 0, a_x): +X across -> +Z forward
    yaw = np.unwrap(np.arctan2(fwd[:, 0], fwd[:, 2]))
    return yaw, across


def _end_window(T: int, fps: float) -> int:
    return int(max(2, min(round(TURN_END_SECONDS * fps), T // 4)))


def _turn_from_yaw(yaw: np.ndarray, fps: float) -> float:
    """Unwrapped yaw [T] (radians) -> facing change in degrees: a straight line is fitted to the yaw of
    the first and of the last TURN_END_SECONDS and evaluated at the first / last frame (averages
    the gait's sway like a mean, and a turn at a constant rate comes out exact)."""
    T = len(yaw)
    k = _end_window(T, fps)
    t = np.arange(k, dtype=np.float64)
    a = np.polyfit(t, yaw[:k], 1)
    b = np.polyfit(t, yaw[-k:], 1)
    return float(np.degrees(np.polyval(b, k - 1) - np.polyval(a, 0)))


def turn_degrees(positions: np.ndarray, skeleton: Skeleton, fps: float) -> float:
    """Total facing change from the first to the last frame (degrees, signed; left = counter-clockwise
    seen from above > 0; see `facing` and `_turn_from_yaw`)."""
    yaw, _ = facing(positions, skeleton)
    return _turn_from_yaw(yaw, fps)


def _clean_contacts(c: np.ndarray, n: int = CONTACT_SMOOTH) -> np.ndarray:
    """Majority filter of a bool series [T] over n frames (removes one- or two-frame flicker)."""
    if len(c) < n:
        return c.copy()
    return _moving_average(c.astype(np.float64)[:, None], n)[:, 0] > 0.5


def _onsets(c: np.ndarray) -> int:
    return int(np.sum(c[1:] & ~c[:-1]))


def _angle(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Angle at b of a-b-c, degrees, [T]."""
    u, v = a - b, c - b
    cos = (u * v).sum(-1) / np.maximum(np.linalg.norm(u, axis=-1) * np.linalg.norm(v, axis=-1), 1e-9)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


# ============================================================================== features


def motion_features(positions: np.ndarray, skeleton: Skeleton, fps: float) -> np.ndarray:
    """[len(FEATURE_NAMES)] float64 features of one clip (module doc): positions [T, J, 3] cm, Y up."""
    from flowcore.motion.contacts import foot_contacts

    _need(skeleton, JUDGE_ROLES)
    P = np.asarray(positions, np.float64)
    if P.ndim != 3 or P.shape[1] != skeleton.num_joints or P.shape[2] != 3:
        raise InputError(f"positions must be [T, {skeleton.num_joints}, 3], got {list(P.shape)}")
    T = P.shape[0]
    if T < 4:
        raise InputError(f"the judge needs at least 4 frames, got {T}")
    if not np.all(np.isfinite(P)):
        raise InputError("positions contain NaN or inf")
    fps = float(fps)
    dur = (T - 1) / fps
    ix = skeleton.index
    pel = P[:, ix("pelvis")]
    head = P[:, ix("head")]
    neck = P[:, ix("neck")] if skeleton.has("neck") else head
    feet = skeleton.contact_joints()
    foot_level = float(np.median(P[:, feet, 1].min(axis=1)))  # the clip's own foot level (heights only)
    f: dict[str, float] = {}

    # root and path
    v_root = _velocity(pel, fps)
    hs = np.linalg.norm(v_root[:, [0, 2]], axis=-1)
    f["root_speed_mean"], f["root_speed_std"], f["root_speed_p95"] = hs.mean(), hs.std(), np.percentile(hs, 95)
    disp = pel[-1] - pel[0]
    disp[1] = 0.0
    path = float(np.linalg.norm(np.diff(pel[:, [0, 2]], axis=0), axis=-1).sum())
    f["net_speed"] = float(np.linalg.norm(disp)) / dur
    f["straightness"] = float(np.linalg.norm(disp)) / path if path > 1.0 else 1.0
    yaw, across = facing(P, skeleton)
    k0 = _end_window(T, fps)
    a0 = across[:k0].mean(0)
    a0[1] = 0.0
    a0 /= max(np.linalg.norm(a0), 1e-9)
    f0 = np.cross(a0, UP)
    f["forward_rate"] = float(disp @ f0) / dur
    f["lateral_rate"] = float(disp @ a0) / dur
    ph = pel[:, 1] - foot_level
    f["root_height"] = ph.mean()
    f["root_height_ratio"] = ph.mean() / max(skeleton.hip_height(), 1e-6)
    f["root_height_std"] = ph.std()
    f["root_vspeed_mean"] = np.abs(v_root[:, 1]).mean()

    # turning
    f["turn_deg"] = _turn_from_yaw(yaw, fps)
    f["turn_abs_deg"] = abs(f["turn_deg"])
    ys = _moving_average(yaw[:, None], max(1, round(0.2 * fps)))[:, 0]
    f["yaw_rate_p95"] = float(np.percentile(np.abs(np.degrees(_velocity(ys, fps))), 95))

    # posture: pelvis -> neck in the body frame
    fwd = np.cross(across, UP)
    sp = neck - pel
    f_comp, l_comp = (sp * fwd).sum(-1), (sp * across).sum(-1)
    lean_f = np.degrees(np.arctan2(f_comp, np.maximum(sp[:, 1], 1e-6)))
    lean_s = np.degrees(np.arctan2(l_comp, np.maximum(sp[:, 1], 1e-6)))
    f["lean_forward_mean"], f["lean_forward_std"], f["lean_side_mean"] = lean_f.mean(), lean_f.std(), lean_s.mean()

    # feet: contacts on the clip's own floor (the judge of motion; the floor is judged elsewhere)
    c = foot_contacts(P, skeleton, fps)  # [T, 4] L heel, L toe, R heel, R toe
    cl, cr = _clean_contacts(c[:, 0] | c[:, 1]), _clean_contacts(c[:, 2] | c[:, 3])
    steps = _onsets(cl) + _onsets(cr)
    f["step_frequency"] = steps / dur
    f["contact_share"] = float(np.mean(cl | cr))
    f["double_support_share"] = float(np.mean(cl & cr))
    f["flight_share"] = float(np.mean(~cl & ~cr))
    la, ra = P[:, ix("left_ankle")], P[:, ix("right_ankle")]
    f["ankle_speed_mean"] = 0.5 * (np.linalg.norm(_velocity(la, fps), axis=-1).mean()
                                   + np.linalg.norm(_velocity(ra, fps), axis=-1).mean())
    f["foot_lift"] = float(np.percentile(np.maximum(la[:, 1], ra[:, 1]) - foot_level, 95))
    f["stride_length"] = path / steps if steps else 0.0

    # arms, in the body frame of each frame
    hy = head[:, 1]
    wr = {s: P[:, ix(f"{s}_wrist")] for s in ("left", "right")}
    el = {s: P[:, ix(f"{s}_elbow")] for s in ("left", "right")}
    sh = {s: P[:, ix(f"{s}_arm")] for s in ("left", "right")}
    speed = {}
    for s in ("left", "right"):
        rel = wr[s] - pel
        f[f"{s}_wrist_height"] = float(np.percentile(wr[s][:, 1] - hy, 90))
        f[f"{s}_above_head"] = float(np.mean(wr[s][:, 1] > hy))
        speed[s] = float(np.linalg.norm(_velocity(rel, fps), axis=-1).mean())
        f[f"{s}_wrist_speed"] = speed[s]
        f[f"{s}_arm_swing"] = float(((rel * fwd).sum(-1)).std())
        lat = ((wr[s] - el[s]) * across).sum(-1)
        f[f"{s}_wrist_lateral_speed"] = float(np.abs(_velocity(lat, fps)).mean())
        f[f"{s}_elbow_height"] = float((el[s][:, 1] - sh[s][:, 1]).mean())
    f["wrist_spread"] = float(np.linalg.norm((wr["left"] - wr["right"])[:, [0, 2]], axis=-1).mean())
    f["wrist_height_asymmetry"] = f["left_wrist_height"] - f["right_wrist_height"]
    f["wrist_speed_asymmetry"] = (speed["left"] - speed["right"]) / max(speed["left"] + speed["right"], 1e-6)

    # whole body
    vel = _velocity(P, fps)
    acc = _velocity(vel, fps)
    jerk = _velocity(acc, fps)
    f["log_acceleration"] = math.log1p(float(np.linalg.norm(acc, axis=-1).mean()))
    f["log_jerk"] = math.log1p(float(np.linalg.norm(jerk, axis=-1).mean()))
    f["body_speed_mean"] = float(np.linalg.norm(_velocity(P - pel[:, None], fps), axis=-1).mean())
    f["head_height"] = float((hy - foot_level).mean())
    f["head_bob"] = float(hy.std())
    knees = [_angle(P[:, ix(f"{s}_hip")], P[:, ix(f"{s}_knee")], P[:, ix(f"{s}_ankle")]) for s in ("left", "right")]
    f["knee_angle_mean"] = float(np.mean([k.mean() for k in knees]))
    f["knee_angle_p5"] = float(np.mean([np.percentile(k, 5) for k in knees]))

    out = np.array([float(f[n]) for n in FEATURE_NAMES])
    return np.where(np.isfinite(out), out, 0.0)


# ============================================================================== plausibility


def standing_level(positions: np.ndarray, skeleton: Skeleton) -> float:
    """The floor height (cm) flowcore.motion.contacts.foot_contacts estimates for a clip: a low percentile of
    the foot joints' heights minus their standing heights (the toe joint's centre stands this high
    when the foot is flat on the floor)."""
    from flowcore.motion.contacts import FLOOR_PERCENTILE, rest_lift

    P = np.asarray(positions, np.float64)
    rel = P[:, skeleton.contact_joints(), 1] - rest_lift(skeleton)[None]
    return float(np.percentile(rel, FLOOR_PERCENTILE))


@dataclass
class ClipPlausibility:
    """Per-clip arrays for pooled plausibility statistics (cm, cm/s, cm/s^2)."""

    skate: np.ndarray  # horizontal speed of foot joints on contact frames (contacts on the clip's own floor)
    skate_real: np.ndarray  # the same, contacts at the real takes' standing level above y = 0 (empty if not given)
    lowest_foot: np.ndarray  # [T] lowest foot-joint height per frame (y = 0 as given)
    below_floor: np.ndarray  # [T] bool: some foot joint below y = 0
    acceleration: float  # mean joint acceleration magnitude
    contact_share: float  # share of foot-joint frames in contact (own floor)


def plausibility(positions: np.ndarray, skeleton: Skeleton, fps: float, real_level: float | None = None
                 ) -> ClipPlausibility:
    """Physical checks of one clip (module doc). Heights on the real floor y = 0 as given. Contacts
    (flowcore.motion.contacts.foot_contacts: near the floor and slower than half a body height per second)
    on the clip's own floor estimate, so that skating is measured apart from sinking / floating; with
    `real_level` (cm: where real capture's foot joints stand above y = 0, `standing_level` of real
    takes) also on that fixed level (`skate_real`)."""
    from flowcore.motion.contacts import foot_contacts

    P = np.asarray(positions, np.float64)
    feet = skeleton.contact_joints()
    hspeed = np.linalg.norm(_velocity(P[:, feet][..., [0, 2]], fps), axis=-1)  # [T, 4]
    c_own = foot_contacts(P, skeleton, fps)
    skate_real = hspeed[foot_contacts(P, skeleton, fps, floor=real_level)] if real_level is not None else np.zeros(0)
    acc = _velocity(_velocity(P, fps), fps)
    y = P[:, feet, 1]
    return ClipPlausibility(skate=hspeed[c_own], skate_real=skate_real, lowest_foot=y.min(axis=1),
                            below_floor=(y < 0.0).any(axis=1), acceleration=float(np.linalg.norm(acc, axis=-1).mean()),
                            contact_share=float(c_own.mean()))


def pooled_plausibility(items: Sequence[ClipPlausibility], locomotion: Sequence[bool] | None = None) -> dict[str, Any]:
    """Pooled over clips (every contact frame / frame counts once); acceleration: mean of clip means."""
    def cat(key: str, sel: Sequence[bool] | None = None) -> np.ndarray:
        arrs = [getattr(it, key) for i, it in enumerate(items) if sel is None or sel[i]]
        return np.concatenate(arrs) if arrs else np.zeros(0)

    def skate(v: np.ndarray) -> dict[str, Any]:
        if v.size == 0:
            return {"n": 0, "mean": None, "median": None, "share_over": None}
        return {"n": int(v.size), "mean": float(v.mean()), "median": float(np.median(v)),
                "share_over": float(np.mean(v > SKATE_THRESHOLD))}

    low = cat("lowest_foot")
    out = {
        "clips": len(items),
        "skate": skate(cat("skate")),
        "skate_real_level": skate(cat("skate_real")),
        "contact_share": float(np.mean([it.contact_share for it in items])) if items else None,
        "lowest_foot_median": float(np.median(low)) if low.size else None,
        "below_floor_share": float(np.mean(cat("below_floor"))) if low.size else None,
        "acceleration_mean": float(np.mean([it.acceleration for it in items])) if items else None,
    }
    if locomotion is not None:
        out["skate_locomotion"] = skate(cat("skate", locomotion))
    return out


# ============================================================================== classifiers


def _standardiser(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mu = X.mean(0)
    sd = X.std(0)
    return mu, np.where(sd > 1e-9, sd, 1.0)


def knn_predict(Xtr: np.ndarray, ytr: np.ndarray, Xq: np.ndarray, k: int = KNN_K, exclude_self: bool = False
                ) -> np.ndarray:
    """Majority vote of the k nearest training rows (Euclidean); ties -> the class of the nearest
    tied neighbour. `exclude_self`: Xq is Xtr and row i ignores itself (leave-one-out)."""
    d = (Xq ** 2).sum(1)[:, None] - 2 * Xq @ Xtr.T + (Xtr ** 2).sum(1)[None]
    if exclude_self:
        np.fill_diagonal(d, np.inf)
    order = np.argsort(d, axis=1, kind="stable")[:, :k]
    out = np.empty(len(Xq), dtype=ytr.dtype)
    for i, nb in enumerate(order):
        labs = ytr[nb]
        vals, counts = np.unique(labs, return_counts=True)
        best = vals[counts == counts.max()]
        out[i] = next(lab for lab in labs if lab in best)
    return out


def _softmax(z: np.ndarray) -> np.ndarray:
    z = z - z.max(1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(1, keepdims=True)


def logistic_fit(X: np.ndarray, y: np.ndarray, n_classes: int, C: float = LOGISTIC_C, w0: np.ndarray | None = None,
                 maxiter: int = 500) -> np.ndarray:
    """Multinomial logistic regression, sum of cross-entropies + ||W||^2 / (2C) (bias not penalised),
    L-BFGS (scipy). X standardised [N, F], y int [N] -> W [F + 1, K] (last row = bias)."""
    from scipy.optimize import minimize

    N, F = X.shape
    Xb = np.concatenate([X, np.ones((N, 1))], 1)
    Y = np.eye(n_classes)[y]
    reg = np.ones((F + 1, 1))
    reg[-1] = 0.0

    def loss(w: np.ndarray) -> tuple[float, np.ndarray]:
        W = w.reshape(F + 1, n_classes)
        Z = Xb @ W
        Z = Z - Z.max(1, keepdims=True)
        lse = np.log(np.exp(Z).sum(1))
        val = float((lse - (Z * Y).sum(1)).sum() + 0.5 / C * ((W * reg) ** 2).sum())
        g = Xb.T @ (_softmax(Z) - Y) + (W * reg) / C
        return val, g.ravel()

    start = np.zeros((F + 1) * n_classes) if w0 is None else w0.ravel()
    res = minimize(loss, start, jac=True, method="L-BFGS-B", options={"maxiter": maxiter})
    return res.x.reshape(F + 1, n_classes)


def logistic_predict(W: np.ndarray, X: np.ndarray) -> np.ndarray:
    return np.argmax(np.concatenate([X, np.ones((len(X), 1))], 1) @ W, axis=1)


@dataclass
class Judge:
    """kNN + logistic classifiers of content and style over standardised FEATURE_NAMES (module doc)."""

    mean: np.ndarray
    std: np.ndarray
    X: np.ndarray  # standardised training features
    labels: dict[str, np.ndarray]  # task -> int labels of the training rows
    classes: dict[str, list[str]]  # task -> class names
    weights: dict[str, np.ndarray] = field(default_factory=dict)  # task -> logistic W

    TASKS = ("content", "style")

    @classmethod
    def fit(cls, X: np.ndarray, content: Sequence[str], style: Sequence[str],
            classes: dict[str, Sequence[str]] | None = None) -> "Judge":
        X = np.asarray(X, np.float64)
        mu, sd = _standardiser(X)
        Z = (X - mu) / sd
        classes = {t: list(classes[t]) if classes and t in classes else sorted(set(v))
                   for t, v in (("content", content), ("style", style))}
        labels = {t: np.array([classes[t].index(v) for v in vals])
                  for t, vals in (("content", content), ("style", style))}
        j = cls(mu, sd, Z, labels, classes)
        for t in cls.TASKS:
            j.weights[t] = logistic_fit(Z, labels[t], len(classes[t]))
        return j

    def standardise(self, X: np.ndarray) -> np.ndarray:
        return (np.asarray(X, np.float64).reshape(-1, len(self.mean)) - self.mean) / self.std

    def predict(self, X: np.ndarray) -> dict[str, dict[str, list[str]]]:
        """{task: {"knn": [class names], "logistic": [...]}} for rows X (raw features)."""
        Z = self.standardise(X)
        out: dict[str, dict[str, list[str]]] = {}
        for t in self.TASKS:
            names = self.classes[t]
            out[t] = {"knn": [names[i] for i in knn_predict(self.X, self.labels[t], Z)],
                      "logistic": [names[i] for i in logistic_predict(self.weights[t], Z)]}
        return out

    def loo(self, folds: int = 10, seed: int = 0) -> dict[str, dict[str, float]]:
        """The ceiling on the fitting takes: kNN leave-one-out (exact); logistic regression by
        `folds`-fold cross-validation (folds of a seeded permutation; each refit starts from the full
        fit's weights; exact leave-one-out would cost one L-BFGS fit per take). The standardisation of
        the full fit is kept (it uses no labels)."""
        out: dict[str, dict[str, float]] = {}
        N = len(self.X)
        fold = np.random.default_rng(seed).permutation(N) % max(2, int(folds))
        for t in self.TASKS:
            y = self.labels[t]
            knn = knn_predict(self.X, y, self.X, exclude_self=True)
            pred = np.empty(N, dtype=np.int64)
            for k in np.unique(fold):
                te = fold == k
                W = logistic_fit(self.X[~te], y[~te], len(self.classes[t]), w0=self.weights[t], maxiter=300)
                pred[te] = logistic_predict(W, self.X[te])
            out[t] = {"knn_loo": float(np.mean(knn == y)), "logistic_cv": float(np.mean(pred == y)), "n": N,
                      "folds": int(max(2, int(folds)))}
        return out

    def nearest_distance(self, X: np.ndarray) -> np.ndarray:
        """Distance (standardised feature space) of each row to its nearest training row."""
        Z = self.standardise(X)
        d = (Z ** 2).sum(1)[:, None] - 2 * Z @ self.X.T + (self.X ** 2).sum(1)[None]
        return np.sqrt(np.maximum(d.min(1), 0.0))


# ============================================================================== scoring rows


@dataclass
class Clip:
    """One judged clip: positions in the world frame (cm), its skeleton, fps, label, origin."""

    positions: np.ndarray
    skeleton: Skeleton
    fps: float
    content: str
    style: str
    name: str = ""
    prompt: str = ""


def featurise(clips: Sequence[Clip]) -> np.ndarray:
    return np.stack([motion_features(c.positions, c.skeleton, c.fps) for c in clips]) if clips else \
        np.zeros((0, len(FEATURE_NAMES)))


def _acc(pred: Sequence[str], true: Sequence[str]) -> float | None:
    return float(np.mean([p == t for p, t in zip(pred, true)])) if len(true) else None


def score_row(judge: Judge, clips: Sequence[Clip], X: np.ndarray | None = None, real_level: float | None = None
              ) -> dict[str, Any]:
    """Accuracies (overall, per content), turn table entries, plausibility and novelty of one row."""
    X = featurise(clips) if X is None else X
    pred = judge.predict(X)
    content = [c.content for c in clips]
    style = [c.style for c in clips]
    row: dict[str, Any] = {"n": len(clips)}
    for t, true in (("content", content), ("style", style)):
        row[t] = {m: _acc(pred[t][m], true) for m in ("knn", "logistic")}
    per: dict[str, Any] = {}
    for ct in judge.classes["content"]:
        sel = [i for i, c in enumerate(content) if c == ct]
        if sel:
            per[ct] = {"n": len(sel),
                       **{f"content_{m}": _acc([pred["content"][m][i] for i in sel], [ct] * len(sel))
                          for m in ("knn", "logistic")},
                       **{f"style_{m}": _acc([pred["style"][m][i] for i in sel], [style[i] for i in sel])
                          for m in ("knn", "logistic")}}
    row["per_content"] = per
    confusion: dict[str, dict[str, int]] = {}
    for t_, p_ in zip(content, pred["content"]["logistic"]):
        confusion.setdefault(t_, {}).setdefault(p_, 0)
        confusion[t_][p_] += 1
    row["content_confusion_logistic"] = confusion
    ti = FEATURE_NAMES.index("turn_deg")
    turns: dict[str, Any] = {}
    for ct in list(TURN_CONTENTS) + ["walk"]:
        v = np.array([X[i, ti] for i, c in enumerate(content) if c == ct])
        if v.size == 0:
            continue
        e: dict[str, Any] = {"n": int(v.size), "median": float(np.median(v)), "min": float(v.min()),
                             "max": float(v.max()), "median_abs": float(np.median(np.abs(v)))}
        if ct in TURN_CONTENTS:
            e["share_right_way"] = float(np.mean(TURN_CONTENTS[ct] * v >= TURN_THRESHOLD))
        turns[ct] = e
    row["turn"] = turns
    plaus = [plausibility(c.positions, c.skeleton, c.fps, real_level) for c in clips]
    row["plausibility"] = pooled_plausibility(plaus, [c.content in LOCOMOTION for c in clips])
    nd = judge.nearest_distance(X) if len(X) else np.zeros(0)
    row["nearest_train_distance_median"] = float(np.median(nd)) if nd.size else None
    row["clips"] = [{"name": c.name, "prompt": c.prompt, "content": c.content, "style": c.style,
                     "turn_deg": float(X[i, ti]), "frames": int(c.positions.shape[0]),
                     "pred_content": {m: pred["content"][m][i] for m in ("knn", "logistic")},
                     "pred_style": {m: pred["style"][m][i] for m in ("knn", "logistic")},
                     "lowest_foot_median": float(np.median(plaus[i].lowest_foot)),
                     "skate_mean": float(plaus[i].skate.mean()) if plaus[i].skate.size else None,
                     "nearest_train_distance": float(nd[i])} for i, c in enumerate(clips)]
    return row


# ============================================================================== the evaluation


@dataclass
class JudgeSettings:
    """`flowreel eval judge` settings. Sampling defaults are `flowreel generate`'s (flowcore.base.defaults)."""

    seconds: float | None = None  # None: defaults.GENERATE.seconds
    solver: str | None = None
    steps: int | None = None
    w_text: float | None = None
    w_skel: float | None = None
    postprocess: bool | None = None
    heading: str | None = None  # None: defaults.GENERATE.heading
    seeds: int = 1  # generations per label (seed, seed + 1, ...)
    seed: int = 0
    limit: int | None = None  # at most N labels (deterministic order)
    nn: bool = True
    loo: bool = True
    contents: tuple[str, ...] | None = None  # only these contents / styles (None: all of prompts/bandai.yaml)
    styles: tuple[str, ...] | None = None
    # the prompt of a label: its canonical training phrasing, or one of its phrasings held out of
    # training (prompts/bandai.yaml `heldout`; picked by the label's hash), as a user would type it
    phrasing: str = "canonical"

    def resolved(self) -> dict[str, Any]:
        from flowcore.base.defaults import GENERATE as G

        return {"seconds": G.seconds if self.seconds is None else self.seconds,
                "solver": self.solver or G.solver, "steps": self.steps or G.steps,
                "w_text": G.w_text if self.w_text is None else self.w_text,
                "w_skel": G.w_skel if self.w_skel is None else self.w_skel,
                "postprocess": G.postprocess if self.postprocess is None else self.postprocess,
                "heading": self.heading or G.heading,
                "seeds": self.seeds, "seed": self.seed, "limit": self.limit, "nn": self.nn, "loo": self.loo,
                "contents": list(self.contents) if self.contents else None,
                "styles": list(self.styles) if self.styles else None, "phrasing": self.phrasing}


PHRASINGS = ("canonical", "heldout")


def judge_prompt(content: str, style: str, phrasing: str = "canonical") -> str:
    """A label's prompt (JudgeSettings.phrasing): the canonical phrasing, or a held-out one."""
    from flowcore.evaluation.editing import label_prompt
    from flowcore.training.data import bandai_heldout_prompts, unit_hash

    if phrasing == "canonical":
        return label_prompt(content, style)
    if phrasing != "heldout":
        raise InputError(f"phrasing must be one of {', '.join(PHRASINGS)}, not {phrasing!r}")
    options = bandai_heldout_prompts(content, style)
    if not options:
        raise InputError(f"prompts/bandai.yaml holds no held-out phrasing of {content}/{style}")
    return options[int(unit_hash(f"judge:{content}/{style}") * len(options))]


def bandai_label_order() -> tuple[list[str], list[str]]:
    """(contents, styles) in prompts/bandai.yaml order."""
    from flowcore.training.data import _prompt_file

    cfg = _prompt_file("bandai")
    return list(cfg["contents"].keys()), list(cfg["styles"].keys())


def cache_real_clips(view: Any, split: str, frames: int | None = None) -> list[Clip]:
    """Non-mirrored Bandai clips of a split from a data cache (exact FK decode; the cache's clips keep
    the world floor and are canonicalised only in the floor plane and facing, which no feature sees)."""
    from flowcore.evaluation.common import clip_motion

    out = []
    for c in view.clips(split, ["bandai"]):
        lab = view.bandai_label(int(c))
        if lab is None or bool(view.mirrored[c]) or view.clip_len[c] < 4:
            continue
        m = clip_motion(view, int(c), frames=frames)
        out.append(Clip(m.positions(), m.skeleton, m.fps, lab[0], lab[1], str(view.name[c])))
    return out


def _generated(engine: Any, labels: Sequence[tuple[str, str]], s: dict[str, Any], cache: Path | None,
               progress: bool) -> tuple[list[Clip], list[float], int]:
    """One `api.generate` call per (label, seed), as `flowreel generate --prompt P --seed k` makes it.
    Positions are kept in `cache` (an npz keyed by the checkpoint hash and settings) for reruns."""
    import json

    from flowcore.model import api

    key = json.dumps({"ck": engine.checkpoint_hash, **{k: s[k] for k in ("seconds", "solver", "steps", "w_text",
                                                                           "w_skel", "postprocess", "heading")},
                      **({"phrasing": s["phrasing"]} if s.get("phrasing", "canonical") != "canonical" else {})},
                     sort_keys=True)
    store: dict[str, np.ndarray] = {}
    if cache is not None and cache.is_file():
        with np.load(cache, allow_pickle=False) as z:
            if str(z["key"]) == key:
                store = {k: z[k] for k in z.files if k != "key"}
    clips, times, reused = [], [], 0
    jobs = [(ct, st, s["seed"] + r) for r in range(s["seeds"]) for ct, st in labels]
    for n, (ct, st, seed) in enumerate(jobs):
        prompt = judge_prompt(ct, st, s.get("phrasing", "canonical"))
        name = f"{ct}/{st}/seed{seed}"
        if name in store:
            pos = store[name]
            reused += 1
            if f"time:{name}" in store:  # the generation cost of the run that made it
                times.append(float(store[f"time:{name}"]))
        else:
            t0 = time.time()
            m = api.generate(engine, prompt, engine.skeleton, seconds=s["seconds"], samples=1, seed=seed,
                             solver=s["solver"], steps=s["steps"], w_text=s["w_text"], w_skel=s["w_skel"],
                             postprocess=s["postprocess"], heading=s["heading"])[0]
            times.append(time.time() - t0)
            pos = m.positions()
            store[name] = pos
            store[f"time:{name}"] = np.array(times[-1])
            if cache is not None:
                from flowcore.base.atomic import atomic_write

                atomic_write(cache, lambda fh: np.savez(fh, key=np.array(key), **store))
            if progress:
                print(f"judge: generated {n + 1}/{len(jobs)} {prompt!r} seed {seed} in {times[-1]:.1f} s", flush=True)
        clips.append(Clip(np.asarray(pos, np.float64), engine.skeleton, engine.fps, ct, st, name, prompt))
    return clips, times, reused


def _nn_clips(view: Any, engine: Any, gen: Sequence[Clip], frames: int) -> list[Clip]:
    """flowcore.evaluation.generation.nearest_neighbour_features' rule: per prompt the TRAIN clip of the cache
    whose phrasing is closest (MiniLM cosine), its first `frames` frames, labelled with the ASKED label."""
    from flowcore.evaluation.common import clip_motion
    from flowcore.evaluation.generation import nearest_neighbour_features

    _, chosen = nearest_neighbour_features(view, engine.text, [c.prompt for c in gen], [frames] * len(gen))
    out = []
    for g, c in zip(gen, chosen):
        m = clip_motion(view, int(c), frames=frames)
        out.append(Clip(m.positions(), m.skeleton, m.fps, g.content, g.style, f"{view.character[c]}:{view.name[c]}",
                        g.prompt))
    return out


def evaluate_judge(data: str | Path, checkpoint: str | Path | None = None, settings: JudgeSettings | None = None,
                   out_dir: str | Path | None = None, progress: bool = True) -> dict[str, Any]:
    """Fit the judge on the cache's train-split Bandai takes; score real test takes, our generations
    and nearest-neighbour retrieval (module doc). Returns a JSON-able dict."""
    from flowcore.evaluation.common import load_engine
    from flowcore.evaluation.evaluator import CacheView

    s = (settings or JudgeSettings()).resolved()
    t0 = time.time()
    view = CacheView(data)
    contents, styles = bandai_label_order()
    train = cache_real_clips(view, "train")
    test = cache_real_clips(view, "test")
    if not train or not test:
        raise InputError("the cache has no Bandai takes in the train / test split; build it with the bandai2 data",
                         view.root)
    Xtr = featurise(train)
    level = float(np.median([standing_level(c.positions, c.skeleton) for c in train]))
    judge = Judge.fit(Xtr, [c.content for c in train], [c.style for c in train],
                      {"content": contents, "style": styles})
    timing = {"real_features_s": round(time.time() - t0, 1)}
    res: dict[str, Any] = {"settings": s, "features": list(FEATURE_NAMES), "feature_doc": FEATURE_DOC,
                           "classifiers": {"knn_k": KNN_K, "logistic_C": LOGISTIC_C,
                                           "implementation": "numpy / scipy (scikit-learn is not installed)"},
                           "classes": judge.classes, "train_takes": len(train), "data": str(data),
                           "real_standing_level_cm": level}
    if s["loo"]:
        t1 = time.time()
        res["loo"] = judge.loo()
        timing["loo_s"] = round(time.time() - t1, 1)
    engine = load_engine(checkpoint)
    frames = int(round(s["seconds"] * engine.fps))
    rows: dict[str, Any] = {}
    rows["real"] = score_row(judge, test, real_level=level)
    rows["real_first"] = score_row(judge, [Clip(c.positions[:frames], c.skeleton, c.fps, c.content, c.style, c.name)
                                           for c in test], real_level=level)
    for given, known, what in ((s["contents"], contents, "content"), (s["styles"], styles, "style")):
        bad = [x for x in given or () if x not in known]
        if bad:
            raise InputError(f"unknown {what}(s) {', '.join(bad)}; prompts/bandai.yaml has {', '.join(known)}")
    labels = [(ct, st) for ct in (s["contents"] or contents) for st in (s["styles"] or styles)]
    if s["limit"]:
        labels = sorted(labels, key=_label_hash)[: s["limit"]]
    cache = Path(out_dir) / "judge_generated.npz" if out_dir is not None else None
    t1 = time.time()
    gen, gen_times, reused = _generated(engine, labels, s, cache, progress)
    res["generated"] = {"clips": len(gen), "reused": reused, "cache": None if cache is None else str(cache)}
    timing["generate_s"] = round(time.time() - t1, 1)
    timing["generate_s_per_clip"] = round(float(np.mean(gen_times)), 2) if gen_times else None
    timing["generate_s_total_of_clips"] = round(float(np.sum(gen_times)), 1) if gen_times else None
    rows["ours"] = score_row(judge, gen, real_level=level)
    if s["nn"]:
        rows["nn"] = score_row(judge, _nn_clips(view, engine, gen[: len(labels)], frames), real_level=level)
    res["rows"] = rows
    res["row_doc"] = {
        "real": f"real held-out takes (test split, whole takes, n={len(test)})",
        "real_first": f"the same takes, first {frames} frames (the generated length)",
        "ours": f"generated, one clip per label x {s['seeds']} seed(s), the label's canonical phrasing",
        "nn": "the train clip of the cache whose phrasing is closest to the prompt (MiniLM cosine, "
              "flowcore.evaluation.generation's rule), its first frames; the judge was fitted on these takes",
    }
    res["checkpoint"] = str(engine.checkpoint)
    res["checkpoint_hash"] = engine.checkpoint_hash
    res["timing"] = timing
    res["judge_wall_s"] = round(time.time() - t0, 1)
    return res


def _label_hash(cs: tuple[str, str]) -> float:
    from flowcore.training.data import unit_hash

    return unit_hash(f"judge/{cs[0]}/{cs[1]}")


# ============================================================================== markdown


def _p(v: Any, digits: int = 2, pct: bool = False) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{100 * v:.0f}%" if pct else f"{v:.{digits}f}"


ROW_NAMES = {"real": "real held-out takes", "real_first": "real held-out, first 4 s", "ours": "ours (generated)",
             "nn": "nearest-neighbour retrieval"}


def judge_markdown(res: dict[str, Any]) -> str:
    s = res["settings"]
    rows = res["rows"]
    L = [f"Independent judge (flowcore/evaluation/judge.py): {len(res['features'])} hand-made features of world-frame joint "
         f"positions; kNN (k={res['classifiers']['knn_k']}) and multinomial logistic regression "
         f"(C={res['classifiers']['logistic_C']}) fitted only on the {res['train_takes']} real Bandai takes of the "
         f"train split ({res['classifiers']['implementation']}). Generation: `flowreel generate` defaults "
         f"({s['solver']} x {s['steps']}, w_text {s['w_text']}, w_skel {s['w_skel']}, {s['seconds']:g} s, "
         f"post-processing {'on' if s['postprocess'] else 'off'}), one clip per content x style label "
         f"x {s['seeds']} seed(s), prompt = "
         f"{'the label' + chr(39) + 's canonical phrasing' if s.get('phrasing', 'canonical') == 'canonical' else 'a phrasing of the label held out of training'}"
         f"{'; contents ' + ', '.join(s['contents']) if s.get('contents') else ''}"
         f"{'; styles ' + ', '.join(s['styles']) if s.get('styles') else ''}. Chance: content "
         f"{1 / len(res['classes']['content']):.2f}, style {1 / len(res['classes']['style']):.2f}.", ""]
    if "loo" in res:
        lo = res["loo"]
        L += [f"Ceiling on the train takes: kNN leave-one-out content {_p(lo['content']['knn_loo'])}, style "
              f"{_p(lo['style']['knn_loo'])}; logistic {lo['content']['folds']}-fold cross-validation content "
              f"{_p(lo['content']['logistic_cv'])}, style {_p(lo['style']['logistic_cv'])}.", ""]
    L += ["## Accuracy", "", "| row | n | content kNN | content logistic | style kNN | style logistic | "
          "distance to nearest train take (median) |", "|---|---|---|---|---|---|---|"]
    for k, r in rows.items():
        L.append(f"| {ROW_NAMES.get(k, k)} | {r['n']} | {_p(r['content']['knn'])} | {_p(r['content']['logistic'])} | "
                 f"{_p(r['style']['knn'])} | {_p(r['style']['logistic'])} | {_p(r['nearest_train_distance_median'])} |")
    L += ["", "## Per content (content accuracy kNN / logistic; style logistic)", ""]
    keys = list(rows)
    L += ["| content | " + " | ".join(ROW_NAMES.get(k, k) for k in keys) + " |", "|---|" + "---|" * len(keys)]
    for ct in res["classes"]["content"]:
        cells = []
        for k in keys:
            e = rows[k]["per_content"].get(ct)
            cells.append("-" if e is None else f"{_p(e['content_knn'])} / {_p(e['content_logistic'])}; "
                         f"{_p(e['style_logistic'])} (n={e['n']})")
        L.append(f"| {ct} | " + " | ".join(cells) + " |")
    L += ["", f"## Turning (facing change in degrees, left = counter-clockwise from above > 0; right way = "
          f">= {TURN_THRESHOLD:g} deg the asked way)", "",
          "| row | turn-left median [min, max] | left: right way | turn-right median [min, max] | right: right way | "
          "walk: median abs |", "|---|---|---|---|---|---|"]
    for k, r in rows.items():
        t = r["turn"]
        tl, tr, tw = t.get("walk-turn-left"), t.get("walk-turn-right"), t.get("walk")
        L.append(f"| {ROW_NAMES.get(k, k)} | "
                 + (f"{tl['median']:+.0f} [{tl['min']:+.0f}, {tl['max']:+.0f}] (n={tl['n']}) | "
                    f"{_p(tl['share_right_way'], pct=True)} | " if tl else "- | - | ")
                 + (f"{tr['median']:+.0f} [{tr['min']:+.0f}, {tr['max']:+.0f}] (n={tr['n']}) | "
                    f"{_p(tr['share_right_way'], pct=True)} | " if tr else "- | - | ")
                 + (f"{tw['median_abs']:.0f} |" if tw else "- |"))
    L += ["", "## Plausibility (floor y = 0 as given; pooled over clips)", "",
          "Skate: horizontal speed of a foot joint on its contact frames (flowcore.motion.contacts.foot_contacts on the "
          "clip's own floor estimate, so sliding is measured apart from sinking; `real level`: contacts where real "
          f"capture's foot joints stand, {res.get('real_standing_level_cm', float('nan')):.2f} cm above y = 0). "
          "Lowest foot joint: per frame the lowest of ankles and toes (real capture: joint centres above the sole). "
          "Locomotion: walk, turns, run.", "",
          "| row | skate mean / median (cm/s) | skate > 20 cm/s | locomotion > 20 cm/s | skate, real level: mean / "
          "median, > 20 cm/s | lowest foot joint, median (cm) | frames with a foot joint below y=0 | joint "
          "acceleration (cm/s^2) |", "|---|---|---|---|---|---|---|---|"]
    for k, r in rows.items():
        p = r["plausibility"]
        sk, so, sl = p["skate"], p["skate_real_level"], p.get("skate_locomotion") or {}
        L.append(f"| {ROW_NAMES.get(k, k)} | {_p(sk['mean'], 1)} / {_p(sk['median'], 2)} | "
                 f"{_p(sk['share_over'], pct=True)} | {_p(sl.get('share_over'), pct=True)} | "
                 f"{_p(so['mean'], 1)} / {_p(so['median'], 2)}, {_p(so['share_over'], pct=True)} | "
                 f"{_p(p['lowest_foot_median'], 1)} | "
                 f"{_p(p['below_floor_share'], pct=True)} | {_p(p['acceleration_mean'], 0)} |")
    if "ours" in rows:
        conf = rows["ours"]["content_confusion_logistic"]
        L += ["", "## Ours: content confusion (logistic; rows = asked, columns = judged)", "",
              "| asked \\ judged | " + " | ".join(res["classes"]["content"]) + " |",
              "|---|" + "---|" * len(res["classes"]["content"])]
        for ct in res["classes"]["content"]:
            if ct in conf:
                L.append(f"| {ct} | " + " | ".join(str(conf[ct].get(c, "")) for c in res["classes"]["content"]) + " |")
    L += ["", "Rows: " + "; ".join(f"{ROW_NAMES.get(k, k)}: {v}" for k, v in res.get("row_doc", {}).items()) + ".",
          "", "Features: " + ", ".join(res["features"]) + " (definitions in judge.json `feature_doc`)."]
    if res.get("checkpoint"):
        L += ["", f"Checkpoint: {res['checkpoint']} (sha256 {res.get('checkpoint_hash')}); data: {res.get('data')}."]
    t = res.get("timing", {})
    g = res.get("generated") or {}
    if g.get("reused"):
        L += ["", f"{g['reused']} of the {g['clips']} generated clips were reused from {g['cache']} "
              "(made by an earlier run with the same checkpoint and sampling settings; `generate_s_total_of_clips` is that run's "
              "sampling time)."]
    if t:
        L += ["", "Timing (s): " + ", ".join(f"{k} {v}" for k, v in t.items()) + "."]
    return "\n".join(L) + "\n"
