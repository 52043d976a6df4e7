"""Real clips in, right motion out: the shipped model on real Mixamo / Bandai clips as a user gives them.

- zero transport (encode on S -> decode on S') IS the Copy baseline, on the floor;
- FlowEdit fades out: tau_min -> 1 returns the zero-transport decode;
- outputs live in the source's world (start position scaled as Copy scales it, facing kept);
- T frames in, T frames out at the source's fps, for clips of any length, without seams.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from flowcore.model import api
from flowcore.motion.baselines import copy_floor_retarget, copy_retarget
from flowcore.model.features import facing_directions
from flowcore.motion.motion import Motion
from flowcore.motion.loading import load_motion
from flowcore.motion.rotations import axis_angle_to_matrix
from flowcore.motion.skeleton import CONTACT_ROLES

torch.set_num_threads(1)
PAIRS = [("BigVegas", "Goblin_m", "Jumping (1)"), ("Aj", "Kaya", "Box Turn"),
         ("Kaya", "Vampire_m", "Standing Death Right 01"), ("Goblin_m", "Aj", "Zombie Stand Up")]


@pytest.fixture(scope="module")
def engine() -> api.Engine:
    return api.Engine.load()


def _mixamo(root, character: str, motion: str) -> Motion:
    return load_motion(root / "mixamo" / character / f"{motion}.bvh.gz", topology="flowreel22")


def _mse(pred: np.ndarray, gt: np.ndarray, height: float) -> float:
    """SAN MSE x10^3 in the world frame: only the first-frame root x/z aligned, no re-flooring."""
    d = np.array([pred[0, 0, 0] - gt[0, 0, 0], 0.0, pred[0, 0, 2] - gt[0, 0, 2]])
    return float(1e3 * (((pred - d) - gt) ** 2).mean() / height ** 2)


def _facing_deg(m: Motion) -> float:
    f = facing_directions(m.positions(), m.skeleton)[0]
    return float(np.degrees(np.arctan2(f[0], f[2])))


def _placed(m: Motion, start_xz: tuple[float, float], facing_deg: float) -> Motion:
    """`m` turned about +Y so that it starts facing `facing_deg` at `start_xz` (cm), heights kept."""
    phi = np.radians(facing_deg - _facing_deg(m))
    R = axis_angle_to_matrix(torch.tensor([0.0, phi, 0.0], dtype=torch.float64)).numpy()
    local = np.array(m.local_rot, copy=True)
    local[:, 0] = R @ local[:, 0]
    root = (m.root_pos - m.root_pos[0] * [1, 0, 1]) @ R.T + [start_xz[0], 0.0, start_xz[1]]
    return Motion(m.skeleton, local, root, m.fps, {})


@pytest.mark.data
def test_zero_transport_is_copy_on_real_pairs(engine, data_root):
    for a, b, motion in PAIRS:
        src, gt = _mixamo(data_root, a, motion), _mixamo(data_root, b, motion)
        zero = api.retarget(engine, src, gt.skeleton, steps=0, postprocess=False, floor=False)
        cp = copy_retarget(src, gt.skeleton)
        assert zero.n_frames == src.n_frames and zero.fps == src.fps
        H = gt.skeleton.height()
        assert _mse(zero.positions(), cp.positions(), H) < 0.01, (a, b, motion)
        # ... and so it scores what Copy scores against Mixamo's own retarget
        assert _mse(zero.positions(), gt.positions(), H) == pytest.approx(
            _mse(cp.positions(), gt.positions(), H), abs=0.01)
        # on the floor: the lowest foot joint sits where Copy puts it (not at the source's height)
        feet = [gt.skeleton.index(r) for r in CONTACT_ROLES]
        assert abs(np.median(zero.positions()[:, feet, 1].min(1)) - np.median(cp.positions()[:, feet, 1].min(1))) < 0.5
        # with the source-floor step zero transport is Copy + floor (the default floor step, the build
        # rule, gives the rule baseline: tests/test_retarget_rule.py)
        zf = api.retarget(engine, src, gt.skeleton, steps=0, postprocess=False, floor_rule=False)
        assert _mse(zf.positions(), copy_floor_retarget(src, gt.skeleton).positions(), H) < 0.01, (a, b, motion)


@pytest.mark.data
def test_flowedit_fades_out_to_the_zero_transport_decode(engine, data_root):
    """tau_min 0.9 and 0.99 on the real model: the output converges to the zero-transport decode."""
    for a, b, motion in PAIRS[:2]:
        src, gt = _mixamo(data_root, a, motion), _mixamo(data_root, b, motion)
        zero = api.retarget(engine, src, gt.skeleton, steps=0, postprocess=False, floor=False).positions()
        dev = {}
        for tau in (0.9, 0.99):
            out = api.retarget(engine, src, gt.skeleton, tau_min=tau, steps=10, postprocess=False, floor=False)
            assert out.n_frames == src.n_frames
            dev[tau] = float(np.abs(out.positions() - zero).mean())
        assert dev[0.99] < 0.5, (motion, dev)
        assert dev[0.99] < dev[0.9], (motion, dev)


@pytest.mark.data
def test_outputs_stay_in_the_source_world(engine, bandai_files):
    """A clip starting at (300, 0, -200) cm facing 135 degrees: retargets start there, travel the
    source's path scaled as Copy scales it (by the build rule's scale with RETARGET.floor_rule) and
    keep the facing; edits start there and keep the facing."""
    from flowcore.base.defaults import RETARGET
    from flowcore.motion.presets import skeleton_preset

    walk = next(p for p in bandai_files if p.name.startswith("dataset-2_walk_normal_"))
    src = _placed(load_motion(walk, topology="flowreel22"), (300.0, -200.0), 135.0)
    assert _facing_deg(src) == pytest.approx(135.0, abs=1e-6)
    for preset in ("tall", "child"):
        tgt = skeleton_preset(preset, src.skeleton)
        k = tgt.hip_height() / src.skeleton.hip_height()
        if RETARGET.floor_rule:  # the build rule's floor step scales the path by (hip width + leg length)
            from flowcore.motion.retarget_rule import build_scale

            k = build_scale(src.skeleton, tgt)
        out = api.retarget(engine, src, tgt, steps=6)
        assert out.n_frames == src.n_frames
        assert np.allclose(out.root_pos[0, [0, 2]], [300.0, -200.0], atol=0.01)
        assert abs(_facing_deg(out) - 135.0) < 3.0
        start = np.array([300.0, -200.0])
        path_dev = np.linalg.norm(out.root_pos[:, [0, 2]] - start - k * (src.root_pos[:, [0, 2]] - start), axis=-1).mean()
        assert path_dev < 2.0, (preset, path_dev)
    ed = api.edit(engine, src, "a person walks forward", "a person walks forward in an exhausted way", steps=6)
    assert ed.n_frames == src.n_frames
    assert np.allclose(ed.root_pos[0, [0, 2]], [300.0, -200.0], atol=0.5)
    assert abs(_facing_deg(ed) - 135.0) < 10.0


def _accel(P: np.ndarray) -> np.ndarray:
    """[T-2] mean joint acceleration magnitude (cm/frame^2) per frame."""
    return np.linalg.norm(P[2:] - 2 * P[1:-1] + P[:-2], axis=-1).mean(-1)


@pytest.mark.data
def test_any_length_without_seams(engine, data_root):
    """A 60-s clip (a real 15-s Mixamo walk played 4x slower) retargets in windows: T frames out,
    and the joint accelerations at window joins are no larger than inside windows."""
    src = _mixamo(data_root, "Kaya", "Catwalk Walk")
    slow = src.resampled(4 * src.fps)
    slow = Motion(slow.skeleton, slow.local_rot, slow.root_pos, src.fps, {})  # 60 s at 60 fps
    assert slow.duration > 59
    tgt = _mixamo(data_root, "Goblin_m", "Catwalk Walk").skeleton
    # the windows' seams alone: without the floor rule, a per-frame post step independent of the
    # windows (on this 4x-slowed walk it raises the 99.5th percentile of joint acceleration from 0.14
    # to 0.24 cm/frame^2 anywhere in the clip, as the model-free `rule` baseline does: 0.24)
    out = api.retarget(engine, slow, tgt, tau_min=0.8, steps=2, postprocess=False, floor_rule=False)
    assert out.n_frames == slow.n_frames and out.fps == slow.fps
    assert out.meta["windows"] > 10
    acc = _accel(out.positions())
    # window joins in output frames: where each window's ramp ends (model fps -> source fps)
    W, K = engine.max_frames, api.window_overlap(engine)
    from flowcore.model.flow import window_starts

    n = int(round(slow.duration * engine.fps))
    ratio = slow.fps / engine.fps
    joins = [int(round(s * ratio)) for s in window_starts(n, W, K)[1:]] + \
            [int(round((s + W) * ratio)) for s in window_starts(n, W, K)[:-1]]
    near = np.concatenate([acc[max(0, j - 3): j + 3] for j in joins if j < len(acc)])
    assert near.max() <= np.percentile(acc, 99.5) + 1e-6, (near.max(), np.percentile(acc, 99.5))
    # and the path is still Copy's: root x/z is integrated across windows, so the transport's small
    # velocity corrections add up; on this in-place walk slowed 4x (out of the training distribution)
    # the shipped model drifts 12.5 cm on average over the minute at these settings (6.0 at the
    # defaults; the step-9,004 model 3.3 / 1.6; docs/RESULTS.md "Cost against clip length"): at most
    # 0.25 cm per second of motion
    cp = copy_retarget(slow, tgt)
    drift = np.linalg.norm(out.root_pos[:, [0, 2]] - cp.root_pos[:, [0, 2]], axis=-1).mean()
    assert drift < 0.25 * slow.duration, drift


@pytest.mark.data
def test_long_edits_and_generation_keep_their_length(engine, data_root):
    """Edit (text) and edit + retarget of a 30-s clip, and a 10-s generation: the asked length out."""
    src = _mixamo(data_root, "Kaya", "Catwalk Walk")
    slow = src.resampled(2 * src.fps)
    slow = Motion(slow.skeleton, slow.local_rot, slow.root_pos, src.fps, {})  # 30 s at 60 fps
    tgt = _mixamo(data_root, "Goblin_m", "Catwalk Walk").skeleton
    for target in (None, tgt):
        out = api.edit(engine, slow, "", "a person walks forward happily", tau_min=0.9, steps=1, target_skeleton=target,
                       postprocess=False)
        assert out.n_frames == slow.n_frames and out.meta["windows"] > 5
        assert np.isfinite(out.positions()).all()
    # the longest shared Mixamo clip as it comes (909 frames at 60 fps)
    longest = api.retarget(engine, src, tgt, steps=1, postprocess=False)
    assert longest.n_frames == src.n_frames == 909 and longest.fps == 60.0
    gen = api.generate(engine, "a person walks forward", frames=300, solver="euler", steps=2, postprocess=False)[0]
    assert gen.n_frames == 300
    acc = _accel(gen.positions())
    assert acc.max() < 50 * np.median(acc) + 1.0  # no blow-up at the window joins of the sampler


def test_window_blend_joins_disagreeing_windows_without_a_jump():
    """Two world-frame windows that disagree on position (an edit that slowed the walk) join with
    continuous root velocity and rotations: no jump at either end of the overlap."""
    from flowcore.motion.topology import default_skeleton

    sk = default_skeleton()
    n, L, K = 200, 120, 40
    starts = [0, n - L]
    t = np.arange(n, dtype=np.float64)
    parts = []
    for s, speed, yaw in zip(starts, (2.0, 1.5), (0.0, 0.3)):
        tt = t[s:s + L]
        root = np.stack([0 * tt, 90 + 0 * tt, speed * tt], -1)  # window 2 starts 40 cm "behind"
        local = np.broadcast_to(np.eye(3), (L, sk.num_joints, 3, 3)).copy()
        local[:, 0] = axis_angle_to_matrix(torch.tensor([0.0, yaw, 0.0], dtype=torch.float64)).numpy()
        parts.append(Motion(sk, local, root, 30.0, {}))
    out = api._blend_windows(parts, starts, n, K)
    assert out.n_frames == n
    v = np.diff(out.root_pos[:, 2])
    assert np.abs(np.diff(v)).max() < 0.05  # velocity changes smoothly from 2.0 to 1.5 cm/frame
    assert v[:60] == pytest.approx(2.0) and v[-60:] == pytest.approx(1.5)
    yaw = np.arctan2(out.local_rot[:, 0, 0, 2], out.local_rot[:, 0, 0, 0])
    assert np.abs(np.diff(yaw)).max() < 0.3 / 20 and yaw[0] == pytest.approx(0.0) and yaw[-1] == pytest.approx(0.3)
