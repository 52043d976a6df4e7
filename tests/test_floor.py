"""The floor step of retargeting (flowcore.motion.baselines.keep_source_floor): the output's feet
keep the source's height over the floor, as Mixamo's own retargeter keeps them, on real clips."""

from __future__ import annotations

import numpy as np
import pytest

from flowcore.motion.baselines import copy_floor_retarget, copy_retarget, keep_source_floor
from flowcore.motion.retarget_methods import baseline_retarget
from flowcore.motion.grounding import floor_check, floor_correction, lowest_foot
from flowcore.motion.motion import Motion
from flowcore.motion.loading import load_motion


def _mixamo(root, character: str, motion: str) -> Motion:
    return load_motion(root / "mixamo" / character / f"{motion}.bvh.gz", topology="flowreel22")


def _mse(pred: np.ndarray, gt: np.ndarray, height: float) -> float:
    """World-frame MSE x10^3 (first-frame root x/z aligned, heights as delivered)."""
    d = np.array([pred[0, 0, 0] - gt[0, 0, 0], 0.0, pred[0, 0, 2] - gt[0, 0, 2]])
    return float(1e3 * (((pred - d) - gt) ** 2).mean() / height ** 2)


def test_correction_follows_contacts_and_bridges_flight():
    """Contact frames get exactly the shift that puts the output where the scaled source is; the
    frames between contacts are interpolated; with no contact at all every frame counts."""
    T = 120
    src = np.full(T, 2.0)
    out = np.concatenate([np.full(60, 9.0), np.full(60, 5.0)])  # 7 cm, then 3 cm too high after x1.5
    c = np.zeros(T, bool)
    c[:40], c[80:] = True, True
    d = floor_correction(src, out, c, 1.5, fps=60.0, smooth_s=0.0)
    assert np.allclose(d[:40], 3.0 - 9.0) and np.allclose(d[80:], 3.0 - 5.0)
    assert np.all(np.diff(d[39:81]) >= -1e-9) and d[40] > d[39] - 1e-9  # a ramp over the flight, no step
    d0 = floor_correction(src, out, np.zeros(T, bool), 1.0, fps=60.0, smooth_s=0.0)
    assert np.allclose(d0, 2.0 - out)
    smooth = floor_correction(src, out, c, 1.5, fps=60.0)
    assert np.abs(np.diff(smooth)).max() < np.abs(np.diff(d)).max() + 1e-9


@pytest.mark.data
def test_same_skeleton_is_a_no_op_and_only_the_root_height_moves(data_root):
    src = _mixamo(data_root, "Kaya", "Box Turn")
    same = copy_floor_retarget(src, src.skeleton)
    assert np.allclose(same.root_pos, src.root_pos, atol=1e-9)
    tgt = _mixamo(data_root, "Goblin_m", "Box Turn").skeleton
    cp, fl = copy_retarget(src, tgt), copy_floor_retarget(src, tgt)
    assert np.array_equal(fl.local_rot, cp.local_rot) and np.array_equal(fl.root_pos[:, [0, 2]], cp.root_pos[:, [0, 2]])
    assert fl.meta["method"] == "copy_floor" and baseline_retarget("copy_floor", src, tgt).meta["floor"] == "source"
    with pytest.raises(ValueError, match="frames"):
        keep_source_floor(cp.take(slice(0, 10)), src)


@pytest.mark.data
@pytest.mark.parametrize("a, b, motion", [("BigVegas", "Goblin_m", "Jumping (1)"), ("Aj", "Goblin_m", "Box Turn"),
                                          ("Kaya", "BigVegas", "Catwalk Walk")])
def test_feet_stand_where_mixamo_puts_them(data_root, a, b, motion):
    """Copy lifts or sinks the feet on other legs; Copy + floor puts them where the source's are
    (scaled), which is where Mixamo's own retarget of the same file has them, and so lowers the
    error against that ground truth."""
    src, gt = _mixamo(data_root, a, motion), _mixamo(data_root, b, motion)
    src = src.with_contacts()
    cp, fl = copy_retarget(src, gt.skeleton), copy_floor_retarget(src, gt.skeleton)
    feet = gt.skeleton.contact_joints()

    def offset(m: Motion) -> float:
        return floor_check(m.positions(), src.contacts, feet)["offset_cm"]

    k = gt.skeleton.hip_height() / src.skeleton.hip_height()
    want = k * floor_check(src.positions(), src.contacts, feet)["offset_cm"]
    assert abs(offset(fl) - want) < 1.0, (offset(fl), want)
    assert abs(offset(fl) - offset(gt)) < abs(offset(cp) - offset(gt)), (offset(fl), offset(cp), offset(gt))
    H = gt.skeleton.height()
    assert _mse(fl.positions(), gt.positions(), H) < _mse(cp.positions(), gt.positions(), H)
    low = lowest_foot(fl.positions(), feet)
    assert np.isfinite(low).all()
