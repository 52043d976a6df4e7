"""The build rule (flowcore.motion.retarget_rule) on real Mixamo and Bandai clips (skipped without
../shared/data): the facts of ../shared/docs/mixamo-retarget-notes.md it is built on, against Mixamo's
own retargets (the ground truth), and what it does on other rigs."""

from __future__ import annotations

import gzip

import numpy as np
import pytest
import torch

from flowcore.base.errors import InputError
from flowcore.model.api import resolve_skeleton
from flowcore.motion.baselines import copy_retarget
from flowcore.motion.retarget_methods import baseline_retarget
from flowcore.motion.motion import Motion
from flowcore.motion.loading import load_motion
from flowcore.motion.retarget_rule import (LEG_ROLES, RuleSettings, build_scale, bvh_rest_root_height, place_by_rule,
                                           rest_ankle_heights, rest_foot_heights, rule_retarget, sitting_weight)
from flowcore.motion.skeleton import Skeleton

torch.set_num_threads(1)
# locomotion and standing clips on builds that Copy gets wrong (bent knees, heavy, slim, tall)
PAIRS = [("Aj", "Goblin_m", "Catwalk Walk"), ("Kaya", "BigVegas", "Running"),
         ("Vampire_m", "Kaya", "Quick Steps"), ("BigVegas", "Mremireh_m", "Injured Walk Left Turn")]


def _mixamo(root, character: str, motion: str) -> Motion:
    return load_motion(root / "mixamo" / character / f"{motion}.bvh.gz", topology="flowreel22")


def _skel(root, character: str) -> Skeleton:
    return resolve_skeleton(str(root / "mixamo" / character), None)


def _hips_cm(m: Motion, gt: Motion) -> float:
    """The notes' hips error: mean per-frame 3D distance of the Hips joint, no alignment (cm)."""
    return float(np.linalg.norm(m.positions()[:, 0] - gt.positions()[:, 0], axis=-1).mean())


def _hierarchy_offsets(path) -> dict[str, np.ndarray]:
    """Rest positions (cm, zero rotation, root OFFSET included) of every joint, read from the BVH
    HIERARCHY by hand: a stack of joints, each position = parent's + OFFSET."""
    pos: dict[str, np.ndarray] = {}
    stack: list[np.ndarray] = []
    name = None
    with gzip.open(path, "rt") as f:
        for line in f:
            t = line.split()
            if not t:
                continue
            if t[0] in ("ROOT", "JOINT"):
                name = t[1].split(":")[-1]
            elif t[0] == "End":
                name = None
            elif t[0] == "OFFSET":
                p = (stack[-1] if stack else np.zeros(3)) + np.array([float(v) for v in t[1:4]])
                stack.append(p)
                if name is not None:
                    pos[name] = p
            elif t[0] == "}":
                stack.pop()
            elif t[0] == "MOTION":
                break
    return pos


@pytest.mark.data
def test_build_scale_is_hip_width_plus_leg_from_the_hierarchy(data_root):
    """s from the skeletons' rest offsets = a hand computation on the BVH HIERARCHY text."""
    def measure(c: str) -> float:
        p = _hierarchy_offsets(data_root / "mixamo" / "tpose" / f"{c}.bvh.gz")
        legs = [np.linalg.norm(p[f"{s}UpLeg"] - p[f"{s}Foot"]) for s in ("Left", "Right")]
        return float(np.linalg.norm(p["LeftUpLeg"] - p["RightUpLeg"]) + np.mean(legs))

    for a, b in (("Aj", "Goblin_m"), ("BigVegas", "Kaya"), ("Vampire_m", "Mremireh_m")):
        s = build_scale(_skel(data_root, a), _skel(data_root, b))
        assert s == pytest.approx(measure(b) / measure(a), rel=1e-9), (a, b)
    # the root OFFSET y read for the exact floor: the hand parse's Hips height
    p = _hierarchy_offsets(data_root / "mixamo" / "tpose" / "Goblin_m.bvh.gz")
    assert bvh_rest_root_height(data_root / "mixamo" / "tpose" / "Goblin_m.bvh.gz") == pytest.approx(p["Hips"][1])


@pytest.mark.data
def test_rule_lowers_the_hips_error_of_copy(data_root):
    """Against Mixamo's own retarget, the rule's hips are closer than Copy's on every pair, and the
    whole-body world MSE is lower too (what `flowreel eval retarget` scores)."""
    from flowcore.evaluation.retargeting import score_user

    copy_h, rule_h = [], []
    for a, b, motion in PAIRS:
        src, gt, tp = _mixamo(data_root, a, motion), _mixamo(data_root, b, motion), _skel(data_root, b)
        cp, ru = copy_retarget(src, tp), rule_retarget(src, tp)
        copy_h.append(_hips_cm(cp, gt))
        rule_h.append(_hips_cm(ru, gt))
        assert rule_h[-1] < copy_h[-1], (a, b, motion, copy_h[-1], rule_h[-1])
        assert score_user(ru, gt, tp, old=False)["mse"] < score_user(cp, gt, tp, old=False)["mse"], (a, b, motion)
    assert np.mean(rule_h) < 0.75 * np.mean(copy_h), (copy_h, rule_h)


@pytest.mark.data
def test_standing_feet_at_the_targets_rest_ankle_heights(data_root):
    """Ankle contact: where the source's ankle stands at its own rest height, the rule's ankle stands
    at the target's rest height (exact floor from the root OFFSETs), and there the ground truth's does too."""
    a, b, motion = "Aj", "Goblin_m", "Standing Idle 04"
    src, gt, tp = _mixamo(data_root, a, motion), _mixamo(data_root, b, motion), _skel(data_root, b)
    ha = bvh_rest_root_height(data_root / "mixamo" / "tpose" / f"{a}.bvh.gz")
    hb = bvh_rest_root_height(data_root / "mixamo" / "tpose" / f"{b}.bvh.gz")
    out = rule_retarget(src, tp, RuleSettings(contact="ankle"), ha, hb)
    rs, rt = rest_ankle_heights(src.skeleton, ha), rest_ankle_heights(tp, hb)
    s = build_scale(src.skeleton, tp)
    ps, po, pg = src.positions(), out.positions(), gt.positions()
    for k, side in enumerate(("left", "right")):
        j = tp.index(f"{side}_ankle")
        standing = np.abs(ps[:, j, 1] - rs[k]) < 0.5  # cm: the source's ankle at its rest height
        assert standing.sum() > 0.2 * len(ps), side
        # IK puts the ankle exactly at the rule's height: target rest + s x the source's offset
        np.testing.assert_allclose(po[standing, j, 1], rt[k] + s * (ps[standing, j, 1] - rs[k]), atol=1e-6)
        assert np.abs(po[standing, j, 1] - rt[k]).max() <= 0.5 * s + 1e-6
        assert np.median(np.abs(pg[standing, j, 1] - rt[k])) < 1.0, side  # the fact the rule is built on


@pytest.mark.data
def test_foot_contact_puts_a_raised_heels_toe_on_the_targets_floor(data_root):
    """Foot contact: on frames where the source stands on its toe with the heel raised (toe at its
    rest height, ankle well above its own), the output's toe stands at the target's rest toe height
    (+ s x the source toe's offset), its foot keeping the world orientation; the ankle-contact rule
    instead lifts that toe by s x the source ankle's lift, and the ground truth's toe stays down."""
    a, b, motion = "Kaya", "BigVegas", "Running"  # crouches onto the toes: Kaya's foot is 10 cm tall, BigVegas's 27
    src, gt, tp = _mixamo(data_root, a, motion), _mixamo(data_root, b, motion), _skel(data_root, b)
    ha = bvh_rest_root_height(data_root / "mixamo" / "tpose" / f"{a}.bvh.gz")
    hb = bvh_rest_root_height(data_root / "mixamo" / "tpose" / f"{b}.bvh.gz")
    foot = rule_retarget(src, tp, RuleSettings(contact="foot", pivot_cm=0.25), ha, hb)
    ankle = rule_retarget(src, tp, RuleSettings(contact="ankle"), ha, hb)
    fs, ft = rest_foot_heights(src.skeleton, ha), rest_foot_heights(tp, hb)
    s = build_scale(src.skeleton, tp)
    ps, pf, pa, pg = src.positions(), foot.positions(), ankle.positions(), gt.positions()
    legs = {sd: tuple(src.skeleton.index(f"{sd}_{r}") for r in LEG_ROLES) for sd in ("left", "right")}
    upright = sitting_weight(ps, legs, src.fps, RuleSettings()) > 0.999  # the contact rule alone (no sitting blend)
    n_checked = 0
    for k, side in enumerate(("left", "right")):
        ja, jt = tp.index(f"{side}_ankle"), tp.index(f"{side}_toe")
        lift_a, lift_t = ps[:, ja, 1] - fs[k, 0], ps[:, jt, 1] - fs[k, 1]
        tiptoe = (np.abs(lift_t) < 0.5) & (lift_a > 4.0) & upright  # cm: toe down, heel up
        n_checked += int(tiptoe.sum())
        if not tiptoe.any():
            continue
        # softmin over the two pivots at 0.25 cm: the toe pivot carries > 1 - exp(-3.5 / 0.25)
        np.testing.assert_allclose(pf[tiptoe, jt, 1], ft[k, 1] + s * lift_t[tiptoe], atol=1e-3)
        assert np.median(pa[tiptoe, jt, 1] - ft[k, 1]) > 2.0  # the ankle rule floats the toe
        assert np.median(np.abs(pg[tiptoe, jt, 1] - ft[k, 1])) < np.median(np.abs(pa[tiptoe, jt, 1] - ft[k, 1]))
    assert n_checked >= 10, n_checked


@pytest.mark.data
def test_no_nan_on_sitting_lying_and_jumping_clips(data_root):
    for a, b, motion in (("Kaya", "Goblin_m", "Laying Idle"), ("Aj", "BigVegas", "Male Sitting Pose"),
                         ("Goblin_m", "Vampire_m", "Jumping (1)")):
        src, tp = _mixamo(data_root, a, motion), _skel(data_root, b)
        out = baseline_retarget("rule", src, tp)
        assert out.meta["method"] == "rule" and out.n_frames == src.n_frames and out.fps == src.fps
        p = out.positions()
        assert np.isfinite(p).all() and np.isfinite(out.local_rot).all()
        # rotations stay rotations after the leg solve
        R = np.asarray(out.local_rot)
        np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
        # bones keep the target's lengths
        for j, par in enumerate(tp.parents):
            if par >= 0:
                np.testing.assert_allclose(np.linalg.norm(p[:, j] - p[:, par], axis=-1), tp.bone_lengths()[j],
                                           rtol=1e-9)


@pytest.mark.data
def test_bandai_onto_a_preset_and_clear_refusals(data_root, bandai_files):
    """flowreel22 rigs other than Mixamo work (a Bandai clip onto the `tall` preset); a skeleton
    without leg roles or of another topology is refused with a message naming the problem."""
    from flowcore.motion.presets import skeleton_preset

    src = load_motion(bandai_files[0], topology="flowreel22")
    tall = skeleton_preset("tall", src.skeleton)
    out = rule_retarget(src, tall)
    assert np.isfinite(out.positions()).all() and out.n_frames == src.n_frames
    s = build_scale(src.skeleton, tall)
    d_src = src.root_pos[-1, [0, 2]] - src.root_pos[0, [0, 2]]
    d_out = out.root_pos[-1, [0, 2]] - out.root_pos[0, [0, 2]]
    assert np.linalg.norm(d_out) == pytest.approx(s * np.linalg.norm(d_src), rel=0.05, abs=2.0)

    bare = Skeleton(src.skeleton.joint_names, src.skeleton.parents, src.skeleton.offsets, {}, "no-roles")
    with pytest.raises(InputError, match="lacks left_hip"):
        place_by_rule(Motion(bare, src.local_rot, src.root_pos, src.fps, {}), src)
    full = load_motion(bandai_files[0])  # the full rig: other joints than flowreel22
    with pytest.raises(InputError, match="same topology"):
        rule_retarget(full, src.skeleton)


@pytest.mark.data
def test_api_floor_rule_at_zero_transport_is_the_rule_baseline(data_root):
    """api.retarget's floor step by the rule: with zero transport (= Copy) it is the rule baseline."""
    from flowcore.model import api

    engine = api.Engine.load()
    a, b, motion = "BigVegas", "Goblin_m", "Jumping (1)"
    src, tp = _mixamo(data_root, a, motion), _skel(data_root, b)
    zr = api.retarget(engine, src, tp, steps=0, postprocess=False, floor=True, floor_rule=True)
    ref = rule_retarget(src, tp)
    assert zr.meta["floor"] == "rule"
    err = np.sqrt(((zr.positions() - ref.positions()) ** 2).sum(-1)).mean()
    assert err < 0.1, err  # cm: the zero-transport decode is Copy to ~0.01 (tests/test_retarget_world.py)


@pytest.mark.data
def test_api_defaults_are_the_floor_step_and_postprocess_on_the_raw_transport(data_root):
    """scripts/retarget_folds.py caches api.retarget(floor=False, postprocess=False) and applies the
    floor step and the post-processing itself: that is what api.retarget at its defaults returns."""
    from flowcore.base.defaults import RETARGET
    from flowcore.model import api
    from flowcore.motion.baselines import keep_source_floor
    from flowcore.motion.postprocess import postprocess_motion

    engine = api.Engine.load()
    src, tp = _mixamo(data_root, "Kaya", "Box Turn"), _skel(data_root, "Mremireh_m")  # 70 frames: one window
    user = api.retarget(engine, src, tp)
    raw = api.retarget(engine, src, tp, floor=False, postprocess=False)
    step = (lambda m: place_by_rule(m, src)) if RETARGET.floor_rule else (lambda m: keep_source_floor(m, src))
    mine = step(raw)
    mine = postprocess_motion(mine) if RETARGET.postprocess else mine
    np.testing.assert_allclose(mine.positions(), user.positions(), atol=1e-6)
