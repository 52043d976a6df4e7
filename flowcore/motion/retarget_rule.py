"""The build rule: a model-free retarget that places the root and the legs the way Mixamo's own
retargeter does (../shared/docs/mixamo-retarget-notes.md; leave-one-character-out folds:
scripts/retarget_folds.py, docs/results/retarget_folds.md).

Copy (flowcore.motion.baselines) puts the source's local rotations on the target and scales the root
by the hip-height ratio. Measured against Mixamo's retargets of one animation onto six characters,
the ground truth instead
- scales the horizontal path by s = (hip width + leg length)_target / (the same)_source, measured in
  the rest pose (hip width = |LeftUpLeg - RightUpLeg|, leg length = |UpLeg - Foot|, both sides'
  mean), applied to the midpoint of the two UpLeg joints, not to the Hips joint;
- takes the height from ground contact: each ankle stands at the target's rest ankle height plus
  s x the source ankle's height above the source's rest ankle height, and the hips follow from the
  leg chain (the two legs' answers, weighted toward the lower foot); in sitting / lying frames (the
  pelvis far from above the ankles) it is closer to the hip-height ratio, so there the rule blends
  back to it;
- with the heel raised (the source's toe at its rest height, its ankle above) the toe carries the
  contact (RuleSettings.contact = "foot", the default): the toe stands at the target's rest toe
  height (+ s x the source toe's lift) and the ankle over it by the target's own foot at the foot's
  world orientation. The ankle rule alone lifts a big-footed target (BigVegas: ankle 27 cm above the
  floor at rest, Kaya 10) by s x the source's heel lift and put the rule behind Copy on such pairs
  (Kaya -> BigVegas 'Running': hips error 9.3 cm vs Copy 8.6; foot contact 7.6);
- re-solves the legs (two-bone IK) so the ankles land there while each foot keeps its world
  orientation; spine, arms and head keep the source's local rotations.

`place_by_rule(out, source)` applies the placement to any retarget `out` of `source` (Copy, or the
model's output: api.retarget's post-step); `rule_retarget(source, target)` = Copy + placement, the
`rule` baseline of `flowreel eval retarget`.

Rest pose: the skeleton's T-pose offsets (for Mixamo: the HIERARCHY OFFSETs at zero rotation, which
flowcore.motion.topology.character_skeleton reads; never the rest files' MOTION frames, which are a
turning clip). A flowreel Skeleton does not keep the BVH root OFFSET, so by default the rest floor is
the lowest rest foot joint (Mixamo toes sit 0-1.9 cm above the true floor); `rest_root_height`
(cm, the root OFFSET y) gives the exact floor where the file is at hand (`bvh_rest_root_height`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flowcore.base.errors import InputError
from flowcore.motion.baselines import copy_retarget
from flowcore.motion.motion import Motion
from flowcore.motion.skeleton import Skeleton

LEG_ROLES = ("hip", "knee", "ankle", "toe")
SIDES = ("left", "right")


@dataclass(frozen=True)
class RuleSettings:
    """What the rule does. `ik`: re-solve the legs so each ankle reaches its rule height (else only
    the root moves: the mean of the two legs' answers). `path`: "rule" (UpLeg-midpoint path x s) or
    "keep" (the horizontal path of the retarget it is applied to). Sitting blend on the source's
    elevation e = (pelvis - ankle midpoint).y / |pelvis - ankle midpoint| (1 standing straight,
    ~0.6 on a chair, ~0 lying): contact rule for e >= sit_hi, the retarget's own height for
    e <= sit_lo, linear in between, smoothed over `smooth_s` seconds."""

    ik: bool = True
    path: str = "rule"
    sit_lo: float = 0.5
    sit_hi: float = 0.8
    smooth_s: float = 0.25
    # the path is scaled about the first frame, so the output starts where `out` (Copy, the model's
    # output) starts: flowreel's world-frame convention (tests/test_retarget_world.py). Mixamo's own
    # retargets scale about the world origin ("origin"): same MSE (the score aligns the first-frame
    # root x/z), ~1 cm lower hips error without alignment on the folds' validation pairs
    anchor: str = "start"
    # how the two legs' root heights combine: their mean (stance_cm = 0), or weighted toward the
    # leg whose source foot is lower above its rest height (softmin with this temperature, cm)
    stance_cm: float = 2.0
    # where each foot meets the ground: "ankle" (the ankle's lift above its rest height, x s) or
    # "foot" (the lower of ankle and toe: with the heel raised the toe carries the contact, and the
    # ankle stands over the target's toe by the target's own foot at the foot's world orientation)
    contact: str = "foot"
    pivot_cm: float = 1.0  # softmin temperature between the ankle and the toe pivot (contact "foot")
    # share of the root height taken from the leg chain; the rest is the retarget's own root height
    # (Copy's hip-height ratio, or the model's); the legs are re-solved to the contact heights either way.
    # The chain alone overshoots where the source's leg pose sits differently on the target's legs
    # (kneeling onto BigVegas, 27-cm ankles: +11..+15 cm)
    chain_weight: float = 0.6
    # contact, stance_cm and chain_weight: the setting chosen on the most leave-one-character-out
    # validation folds (3 of 6; scripts/retarget_folds.py, docs/results/retarget_folds.md)


def _leg_index(sk: Skeleton) -> dict[str, tuple[int, ...]]:
    """(hip, knee, ankle, toe) per side; InputError naming what is missing."""
    missing = [f"{s}_{r}" for s in SIDES for r in LEG_ROLES if not sk.has(f"{s}_{r}")]
    if missing:
        raise InputError(f"the build rule needs leg roles; skeleton {sk.name!r} lacks {', '.join(missing)} "
                         "(load it with a topology such as flowreel22)")
    return {s: tuple(sk.index(f"{s}_{r}") for r in LEG_ROLES) for s in SIDES}


def build_measure(sk: Skeleton) -> float:
    """Hip width + leg length (cm) of the rest pose: |L hip - R hip| + mean |hip - ankle|."""
    rp, legs = sk.rest_positions(), _leg_index(sk)
    (lh, _, la, _), (rh, _, ra, _) = legs["left"], legs["right"]
    return float(np.linalg.norm(rp[lh] - rp[rh])
                 + 0.5 * (np.linalg.norm(rp[lh] - rp[la]) + np.linalg.norm(rp[rh] - rp[ra])))


def build_scale(source: Skeleton, target: Skeleton) -> float:
    """s = build_measure(target) / build_measure(source): the horizontal path scale."""
    return build_measure(target) / build_measure(source)


def rest_foot_heights(sk: Skeleton, rest_root_height: float | None = None) -> np.ndarray:
    """[2, 2] rest heights above the floor (cm) of (left, right) x (ankle, toe): above the lowest rest
    foot joint, or above root - rest_root_height when the root OFFSET y is given."""
    rp, legs = sk.rest_positions(), _leg_index(sk)
    floor = (rp[0, 1] - rest_root_height) if rest_root_height is not None else \
        min(rp[j, 1] for s in SIDES for j in legs[s][2:])
    return np.array([[rp[legs[s][2], 1] - floor, rp[legs[s][3], 1] - floor] for s in SIDES])


def rest_ankle_heights(sk: Skeleton, rest_root_height: float | None = None) -> np.ndarray:
    """[2] (left, right) rest ankle heights above the floor (cm) (rest_foot_heights)."""
    return rest_foot_heights(sk, rest_root_height)[:, 0]


def _softmin_weights(x: np.ndarray, temp: float) -> np.ndarray:
    """Weights over the last axis, toward its smallest entries (temperature `temp`, same unit as x)."""
    z = -(x - x.min(-1, keepdims=True)) / temp
    e = np.exp(z)
    return e / e.sum(-1, keepdims=True)


def bvh_rest_root_height(path: str | Path) -> float:
    """The root joint's OFFSET y (cm) from a BVH HIERARCHY (the rest hip height over the floor)."""
    import gzip

    opener = gzip.open if str(path).endswith(".gz") else open
    with opener(path, "rt") as f:
        for k, line in enumerate(f):
            parts = line.split()
            if parts[:1] == ["OFFSET"]:
                if len(parts) != 4:
                    raise InputError("expected 'OFFSET x y z'", path, k + 1)
                return float(parts[2])
            if k > 50:
                break
    raise InputError("no root OFFSET in the first 50 lines of the HIERARCHY", path)


def sitting_weight(source_pos: np.ndarray, legs: dict[str, tuple[int, ...]], fps: float,
                   st: RuleSettings) -> np.ndarray:
    """[T] in [0, 1]: 1 where the source's pelvis is above its ankles (contact rule), 0 sitting /
    lying (the retarget's own height), from the elevation e of RuleSettings, smoothed."""
    from flowcore.motion.postprocess import moving_average

    mid = 0.5 * (source_pos[:, legs["left"][2]] + source_pos[:, legs["right"][2]])
    v = source_pos[:, 0] - mid  # [T, 3]
    e = v[:, 1] / np.maximum(np.linalg.norm(v, axis=-1), 1e-9)
    w = np.clip((e - st.sit_lo) / max(st.sit_hi - st.sit_lo, 1e-9), 0.0, 1.0)
    window = 2 * int(round(st.smooth_s * fps / 2)) + 1
    return np.clip(moving_average(w[:, None], window)[:, 0], 0.0, 1.0)


def _solve_ankles(local: np.ndarray, root: np.ndarray, sk: Skeleton, legs: dict[str, tuple[int, ...]],
                  want_y: np.ndarray) -> np.ndarray:
    """Local rotations [T, J, 3, 3] with each leg's hip and knee re-solved by two-bone IK so that
    its ankle reaches height want_y[:, side] (x/z where FK puts it), the foot keeping its world
    orientation; knees bend the way they bent."""
    import torch

    from flowcore.motion.kinematics import fk_numpy, two_bone_ik

    g, p = fk_numpy(local, root, sk.offsets, sk.parents)
    out = np.array(local, np.float64, copy=True)
    for k, side in enumerate(SIDES):
        hip, knee, ankle, _ = legs[side]
        target = p[:, ankle].copy()
        target[:, 1] = want_y[:, k]
        a, b, c, t = (torch.from_numpy(np.ascontiguousarray(x)) for x in (p[:, hip], p[:, knee], p[:, ankle], target))
        fwd = torch.from_numpy(np.ascontiguousarray(g[:, ankle][:, :, 2]))  # foot's +Z: where a straight knee bends
        r_a, r_b = two_bone_ik(a, b, c, t, None)
        bend = (b - a) - ((b - a) * (c - a)).sum(-1, keepdim=True) * (c - a) / ((c - a) ** 2).sum(-1, keepdim=True).clamp(min=1e-12)
        straight = (bend.norm(dim=-1) < 1e-3 * (b - a).norm(dim=-1))
        if bool(straight.any()):
            r_a2, r_b2 = two_bone_ik(a, b, c, t, fwd)
            r_a = torch.where(straight[:, None, None], r_a2, r_a)
            r_b = torch.where(straight[:, None, None], r_b2, r_b)
        g_hip = (r_a @ torch.from_numpy(g[:, hip])).numpy()
        g_knee = (r_b @ r_a @ torch.from_numpy(g[:, knee])).numpy()
        g_par = g[:, sk.parents[hip]]
        out[:, hip] = np.swapaxes(g_par, -1, -2) @ g_hip
        out[:, knee] = np.swapaxes(g_hip, -1, -2) @ g_knee
        out[:, ankle] = np.swapaxes(g_knee, -1, -2) @ g[:, ankle]  # foot world orientation kept
    return out


def place_by_rule(out: Motion, source: Motion, settings: RuleSettings = RuleSettings(),
                  source_root_height: float | None = None, target_root_height: float | None = None) -> Motion:
    """`out` (a retarget of `source` onto out.skeleton: same frame count and fps, rotations kept
    above the hips) with its root placed and its legs re-solved by the build rule (module doc).
    `*_root_height`: the rest root OFFSET y (cm) of each skeleton where known (rest_ankle_heights)."""
    if out.n_frames != source.n_frames:
        raise ValueError(f"place_by_rule: {out.n_frames} output frames vs {source.n_frames} source frames")
    if settings.path not in ("rule", "keep") or settings.anchor not in ("start", "origin") \
            or settings.contact not in ("ankle", "foot"):
        raise ValueError(f"RuleSettings: path 'rule' | 'keep', anchor 'start' | 'origin', contact 'ankle' | 'foot'; "
                         f"got {settings}")
    from flowcore.motion.kinematics import fk_numpy

    S, T = source.skeleton, out.skeleton
    ls, lt = _leg_index(S), _leg_index(T)
    s = build_scale(S, T)
    ps = source.positions()  # [T, J, 3] world cm, floor y = 0
    local = np.asarray(out.local_rot, np.float64)
    _, rel = fk_numpy(local, np.zeros((out.n_frames, 3)), T.offsets, T.parents)  # root at the origin
    root = np.array(out.root_pos, np.float64, copy=True)

    if settings.path == "rule":  # UpLeg midpoint travels the source's midpoint path x s, about the start
        ms = 0.5 * (ps[:, ls["left"][0]] + ps[:, ls["right"][0]])
        mt_rel = 0.5 * (rel[:, lt["left"][0]] + rel[:, lt["right"][0]])
        xz = s * ms[:, [0, 2]] - mt_rel[:, [0, 2]]
        if settings.anchor == "start":  # the output starts where `out` starts
            xz = xz - xz[0] + out.root_pos[0, [0, 2]]
        root[:, [0, 2]] = xz

    f_s = rest_foot_heights(S, source_root_height)  # [2 sides, (ankle, toe)]
    f_t = rest_foot_heights(T, target_root_height)
    ank_s = np.stack([ps[:, ls[side][2], 1] for side in SIDES], -1)  # [T, 2] source ankle heights
    lift_a = ank_s - f_s[:, 0]  # the source ankle above its rest height (cm)
    want = f_t[:, 0] + s * lift_a  # [T, 2] ankle heights asked for, ankle pivot
    lift = lift_a
    if settings.contact == "foot":
        lift_t = np.stack([ps[:, ls[side][3], 1] for side in SIDES], -1) - f_s[:, 1]  # source toe above rest
        drop = np.stack([rel[:, lt[side][2], 1] - rel[:, lt[side][3], 1] for side in SIDES], -1)  # target ankle over toe
        want_t = f_t[:, 1] + s * lift_t + drop  # ankle heights asked for, toe pivot
        pw = _softmin_weights(np.stack([lift_a, lift_t], -1), settings.pivot_cm)  # [T, 2, 2]
        want = pw[..., 0] * want + pw[..., 1] * want_t
        lift = np.minimum(lift_a, lift_t)
    from_leg = want - np.stack([rel[:, lt[side][2], 1] for side in SIDES], -1)  # root y each leg asks for
    w = sitting_weight(ps, ls, source.fps, settings)  # [T]
    legw = _softmin_weights(lift, settings.stance_cm) if settings.stance_cm > 0 else np.full_like(lift, 0.5)
    chain = settings.chain_weight * (legw * from_leg).sum(-1) + (1.0 - settings.chain_weight) * out.root_pos[:, 1]
    root[:, 1] = w * chain + (1.0 - w) * out.root_pos[:, 1]
    if settings.ik:
        now = root[:, 1:2] + np.stack([rel[:, lt[side][2], 1] for side in SIDES], -1)  # ankle y after the root move
        local = _solve_ankles(local, root, T, lt, now + w[:, None] * (want - now))
    meta = dict(out.meta) | {"floor": "rule", "build_scale": round(s, 5), "rule_ik": settings.ik,
                             "rule_path": settings.path}
    return Motion(T, local, root, out.fps, meta, out.contacts)


def rule_retarget(source: Motion, target: Skeleton, settings: RuleSettings = RuleSettings(),
                  source_root_height: float | None = None, target_root_height: float | None = None) -> Motion:
    """The `rule` baseline: Copy (the source's local rotations, root x hip-height ratio), then
    `place_by_rule`. Same topology required (InputError otherwise)."""
    out = place_by_rule(copy_retarget(source, target), source, settings, source_root_height, target_root_height)
    out.meta["method"] = "rule"
    return out
