"""The motion-format registry (issue 22, flowcore.motion.formats, docs/FORMATS.md): each reader and writer
on files made in the formats' published layouts, the round trips, the fit error, and hostile files.

Layouts (as the public code writes them): HumanML3D `new_joints/*.npy` float [T, 22, 3] metres, Y up,
20 fps, SMPL-22 order (paramUtil t2m chain); T2M-GPT `_pred.npy` [1, T, 22, 3]; `new_joint_vecs` [T, 263]
(motion_process.py process_file / recover_from_ric); KIT-ML [T, 21, 3] (kit_kinematic_chain) at 12.5 fps,
in millimetres; MDM `sample/generate.py` `np.save(results.npy, {motion [N, 22, 3, Tmax] float32, text [N],
lengths [N] int64, num_samples, num_repetitions})`.

The clips are made by forward kinematics on an SMPL-like rest skeleton with seeded smooth rotations
(rigid bones, as SMPL's FK and HumanML3D's processed joints are), so a rotation fit can reproduce them.

Tolerances. float32 storage rounds a coordinate of magnitude <= X m by X * 2^-24 (6e-8 m at 1 m); the
FK / IK of a 22-joint chain adds a few such roundings per joint. FIT_TOL_MM = 0.01 mm is ~100 float32
roundings of a 1.5 m coordinate, far below the 1 cm the loader warns at. The 263 round trip through
files sums T float32-rounded velocities (recover_root's cumsum): T * 2^-24 * |x| ~ 1e-5 m at T = 100,
under the issue's 1e-4 m. In float64 the same trip is exact to T * 2^-52 ~ 1e-13 m; 1e-9 leaves room.
"""

from __future__ import annotations

import os
import struct
import time
import tracemalloc
import warnings
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flowcore.base.errors import InputError, InputWarning
from flowcore.cli.main import main
from flowcore.motion.formats import hml_math as H
from flowcore.motion.formats import read_motion, read_motions, write_motion
from devkit.smpl22 import REST, smpl_clip
from flowcore.motion.formats.arrays import MAX_BYTES
from flowcore.motion.formats.kit import NAMES as KIT_NAMES
from flowcore.motion.formats.kit import PARENTS as KIT_PARENTS
from flowcore.motion.formats.positions import smpl22_joints_m

# These tests check the guessed-format notice that pyproject.toml silences elsewhere.
pytestmark = pytest.mark.filterwarnings("always::flowcore.base.errors.InputWarning")

F32 = 2.0 ** -24
FIT_TOL_MM = 0.01
RT_TOL_M = 1e-4  # issue 22: joints -> 263 -> joints

def processed(j: np.ndarray) -> np.ndarray:
    """HumanML3D's processed form of joints: its uniform skeleton (here the rest pose's bone lengths on
    HumanML3D's raw offset directions), floored, root XZ at the origin, frame 0 facing +Z."""
    return H.canonicalise(j, target_offsets=H.skeleton_offsets(REST))


def quiet_read(*args, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", InputWarning)
        return read_motion(*args, **kw)


def caught(fn, *args, **kw):
    """(result, [warning messages]) of fn(*args, **kw)."""
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        out = fn(*args, **kw)
    return out, [str(x.message) for x in w if issubclass(x.category, InputWarning)]


def cli(args: list[str], capsys) -> tuple[int, str, str]:
    try:
        rc = main(args)
    except SystemExit as exc:
        rc = exc.code
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def errors_of(err: str) -> list[str]:
    return [ln for ln in err.splitlines() if ": error: " in ln]


# --------------------------------------------------------------------------------------------------
# HumanML3D joints
# --------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("lead", [False, True], ids=["new_joints", "t2m_gpt_pred"])
def test_humanml3d_joints_read_with_the_guess_named(tmp_path, lead):
    j = processed(smpl_clip(60, seed=1)).astype(np.float32)
    p = tmp_path / "012314.npy"
    np.save(p, j[None] if lead else j)
    item, warns = caught(read_motion, p)
    assert item.format == "humanml3d" and item.motion.fps == 20.0 and item.motion.n_frames == 60
    assert len(warns) == 1 and "read as humanml3d" in warns[0] and str(p) in warns[0]
    assert ("[1, 60, 22, 3]" if lead else "[60, 22, 3]") in warns[0] and "20 fps" in warns[0]
    # the fit reproduces the file's joints (cm in flowreel) on flowreel22
    back = smpl22_joints_m(item.motion)
    assert np.abs(back - j).max() * 1000 < FIT_TOL_MM
    assert item.fit["mean_mm"] < FIT_TOL_MM and item.fit["max_mm"] < FIT_TOL_MM
    assert item.motion.meta["fit_error_mm"] == item.fit and item.motion.meta["format"] == "humanml3d"
    assert item.motion.meta["assumed"]["fps"] == 20.0 and item.motion.meta["assumed"]["cm_per_unit"] == 100.0
    # naming the format gives no warning; --in-fps overrides the 20 fps convention
    item2, warns2 = caught(read_motion, p, "humanml3d")
    assert warns2 == [] and np.array_equal(item2.motion.positions(), item.motion.positions())
    from flowcore.motion.formats.load import read_options

    assert quiet_read(p, options=read_options(fps=30)).motion.fps == 30.0


def test_humanml3d_z_up_and_scale_options(tmp_path):
    j = smpl_clip(30, seed=2)
    zup = np.stack([j[..., 0], -j[..., 2], j[..., 1]], axis=-1)  # (x, y, z) Y-up -> Z-up
    np.save(tmp_path / "z.npy", (zup * 100).astype(np.float64))  # and in cm
    from flowcore.motion.formats.load import read_options

    item = quiet_read(tmp_path / "z.npy", "humanml3d", read_options(up="z", scale=0.01))
    assert np.abs(smpl22_joints_m(item.motion) - j).max() * 1000 < FIT_TOL_MM


def test_humanml3d_writer_layout(tmp_path):
    j = processed(smpl_clip(40, seed=3))
    np.save(tmp_path / "in.npy", j)
    m = quiet_read(tmp_path / "in.npy").motion
    info = write_motion(m, tmp_path / "out.npy")
    assert info["format"] == "humanml3d" and info["units"] == "m" and info["frames"] == 40
    out = np.load(tmp_path / "out.npy", allow_pickle=False)
    assert out.dtype == np.float32 and out.shape == (40, 22, 3)
    assert np.abs(out - j).max() < 1.5 * 4 * F32 + FIT_TOL_MM / 1000  # float32 of <= 1.5 m coordinates
    # a 30 fps motion is written at the format's 20 fps, both ends kept
    m30 = m.resampled(30.0, cover_end=True)
    info = write_motion(m30, tmp_path / "o20.npy")
    assert info["fps"] == 20.0 and info["resampled_from"] == 30.0
    o20 = np.load(tmp_path / "o20.npy")
    assert np.abs(o20[0] - out[0]).max() < 1e-5 and np.abs(o20[-1] - out[-1]).max() < 1e-5


# --------------------------------------------------------------------------------------------------
# HumanML3D 263 features
# --------------------------------------------------------------------------------------------------

def test_features_layout_matches_process_file():
    """Columns as HumanML3D's process_file lays them out, checked where the answer is known directly:
    frame 0 faces +Z (root rotation identity), so ric and velocities of frame 0 are plain differences."""
    j = processed(smpl_clip(50, seed=4))
    f = H.features_from_joints(j)
    assert f.shape == (50, 263)
    np.testing.assert_allclose(f[:-1, 3], j[:-1, 0, 1], atol=1e-12)  # [3] root height
    ric0 = (j[0, 1:] - j[0, 0] * np.array([1.0, 0.0, 1.0])).reshape(-1)
    np.testing.assert_allclose(f[0, 4:67], ric0, atol=1e-9)  # [4:67] root-relative positions
    np.testing.assert_allclose(f[0, 193:259], (j[1] - j[0]).reshape(-1), atol=1e-9)  # [193:259] velocities
    assert set(np.unique(f[:, 259:263])) <= {0.0, 1.0}  # foot contacts
    rot = f[:, 67:193].reshape(50, 21, 6)  # 6D rotations: two orthonormal columns of a rotation matrix
    np.testing.assert_allclose(np.linalg.norm(rot[..., :3], axis=-1), 1.0, atol=1e-9)
    np.testing.assert_allclose(np.sum(rot[..., :3] * rot[..., 3:], axis=-1), 0.0, atol=1e-9)
    # [0] root yaw velocity: its running sum is the root's facing rotation (recover_root) at every frame
    q_rec, _ = H.recover_root(f)
    r_rot = H.inverse_kinematics(np.concatenate([j, j[-1:]]))[:50, 0]
    assert np.abs(np.abs(np.sum(q_rec * r_rot, axis=-1)) - 1.0).max() < 1e-9


def test_round_trip_joints_263_joints_on_processed_joints():
    for seed in range(3):
        j = processed(smpl_clip(100, seed=seed))
        back = H.recover_from_ric(H.features_from_joints(j))
        assert np.abs(back - j).max() < 1e-9, seed  # float64: T * 2^-52 per coordinate (module docstring)


def test_round_trip_on_real_capture(data_root):
    """A real Bandai walk, put in HumanML3D's processed form, survives joints -> 263 -> joints."""
    from flowcore.motion.loading import load_motion

    clips = sorted((data_root / "bandai2" / "data").glob("*walk*.bvh.gz"))[:2]
    for p in clips:
        j = smpl22_joints_m(load_motion(p, topology="flowreel22").resampled(20.0, cover_end=True))
        pj = H.canonicalise(j, target_offsets=H.skeleton_offsets(j[0]))
        assert np.abs(H.recover_from_ric(H.features_from_joints(pj)) - pj).max() < 1e-9, p


def test_unprocessed_joints_come_back_placed_as_the_processing_places_them():
    """For joints not in processed form the trip changes only their placement: floored, root XZ at the
    origin at frame 0, turned about Y to face +Z; bone lengths and the motion itself are kept (our writer
    skips the uniform-skeleton step). docs/FORMATS.md says so."""
    j = smpl_clip(80, seed=5)
    back = H.recover_from_ric(H.features_from_joints(H.canonicalise(j)))
    assert abs(back[..., 1].min()) < 1e-9  # floored
    np.testing.assert_allclose(back[0, 0, [0, 2]], 0.0, atol=1e-9)  # root at the origin
    # a rigid turn about Y + a translation maps the input onto the output (Kabsch on XZ)
    a = j.reshape(-1, 3)
    b = back.reshape(-1, 3)
    ac, bc = a - a.mean(0), b - b.mean(0)
    U, _, Vt = np.linalg.svd(ac[:, [0, 2]].T @ bc[:, [0, 2]])
    R2 = (U @ Vt).T
    resid = bc[:, [0, 2]] - ac[:, [0, 2]] @ R2.T
    assert np.abs(resid).max() < 1e-9 and np.abs(bc[:, 1] - ac[:, 1]).max() < 1e-9
    assert np.abs(back - j).max() > 0.1  # it was moved


def test_263_files_round_trip_and_mean_std(tmp_path):
    j = processed(smpl_clip(100, seed=6))
    np.save(tmp_path / "j.npy", j.astype(np.float32))
    m = quiet_read(tmp_path / "j.npy").motion
    info = write_motion(m, tmp_path / "f.npy", format="humanml3d-263")
    assert info["format"] == "humanml3d-263" and info["frames"] == 100 and info["normalised"] is False
    feats = np.load(tmp_path / "f.npy")
    assert feats.shape == (100, 263) and feats.dtype == np.float32
    item, warns = caught(read_motion, tmp_path / "f.npy")
    assert item.format == "humanml3d-263" and "read as humanml3d-263" in warns[0] and "[100, 263]" in warns[0]
    assert np.abs(smpl22_joints_m(item.motion) - j).max() < RT_TOL_M
    # a model's normalisation: (x - mean) / std; --mean/--std undo it
    rng = np.random.default_rng(0)
    mean, std = feats.mean(0), feats.std(0) + rng.uniform(0.05, 0.1, 263)
    np.save(tmp_path / "mean.npy", mean.astype(np.float32))
    np.save(tmp_path / "std.npy", std.astype(np.float32))
    np.save(tmp_path / "norm.npy", ((feats - mean) / std).astype(np.float32))
    from flowcore.motion.formats.load import read_options

    opt = read_options(mean=str(tmp_path / "mean.npy"), std=str(tmp_path / "std.npy"))
    un = quiet_read(tmp_path / "norm.npy", "humanml3d-263", opt)
    assert np.abs(smpl22_joints_m(un.motion) - j).max() < RT_TOL_M and un.motion.meta["assumed"]["normalised"]
    _, warns = caught(read_motion, tmp_path / "norm.npy", "humanml3d-263")
    assert any("look normalised" in w and "--mean and --std" in w for w in warns)
    with pytest.raises(InputError, match="give both mean and std"):
        read_motion(tmp_path / "norm.npy", "humanml3d-263", read_options(mean=str(tmp_path / "mean.npy")))
    np.save(tmp_path / "bad_std.npy", np.zeros(263, np.float32))
    with pytest.raises(InputError, match="std has 263 entries <= 0"):
        read_motion(tmp_path / "norm.npy", "humanml3d-263", read_options(mean=str(tmp_path / "mean.npy"),
                                                                          std=str(tmp_path / "bad_std.npy")))
    # the writer normalises with the same files
    info = write_motion(m, tmp_path / "n2.npy", format="humanml3d-263", mean=str(tmp_path / "mean.npy"),
                        std=str(tmp_path / "std.npy"))
    assert info["normalised"] is True
    np.testing.assert_allclose(np.load(tmp_path / "n2.npy"), np.load(tmp_path / "norm.npy"), atol=1e-4)


# --------------------------------------------------------------------------------------------------
# KIT-ML
# --------------------------------------------------------------------------------------------------

#: kit21 joints from SMPL-22 ones (LMrot: midway down the foot). KIT's chain skips SMPL's spine2 and
#: collars and hangs head and shoulders off one joint (BLN), so those SMPL joints are kept still: the
#: KIT clip is then rigid on its own chain, as KIT's processed (MMM model) joints are.
KIT_STILL = (6, 12, 13, 14)
KIT_FROM_SMPL = (0, 3, 9, 12, 15, 16, 18, 20, 17, 19, 21, 1, 4, 7, None, 10, 2, 5, 8, None, 11)


def kit_clip_mm(T: int = 50, seed: int = 7) -> np.ndarray:
    j = smpl_clip(T, seed=seed, still=KIT_STILL)
    out = np.zeros((T, 21, 3))
    for k, s in enumerate(KIT_FROM_SMPL):
        out[:, k] = j[:, s] if s is not None else 0.5 * (j[:, 7 if k == 14 else 8] + j[:, 10 if k == 14 else 11])
    return out * 1000.0


@pytest.mark.parametrize("unit,factor", [("mm", 1.0), ("cm", 0.1), ("m", 0.001)])
def test_kit_unit_detected_from_the_body_and_said(tmp_path, unit, factor):
    pos = kit_clip_mm()
    np.save(tmp_path / "kit.npy", (pos * factor).astype(np.float32))
    item, warns = caught(read_motion, tmp_path / "kit.npy", "kit")
    assert item.motion.fps == 12.5 and item.motion.skeleton.name == "kit21_fit"
    msg = [w for w in warns if "KIT joints read as" in w]
    assert len(msg) == 1 and f"read as {unit} (the bones imply a" in msg[0] and "--scale" in msg[0]
    assumed = item.motion.meta["assumed"]
    assert assumed["unit"] == unit and 140 < assumed["body_height_cm"] < 200
    assert np.abs(item.motion.positions() - pos / 10.0).max() * 10 < FIT_TOL_MM  # mm
    assert item.motion.meta["kit_sides"] == "as named"


def test_kit_scale_given_and_mirrored_sides(tmp_path):
    pos = kit_clip_mm()
    np.save(tmp_path / "kit.npy", pos / 1000.0)
    from flowcore.motion.formats.load import read_options

    item, warns = caught(read_motion, tmp_path / "kit.npy", "kit", read_options(scale=1000.0))
    assert not any("read as" in w for w in warns) and item.motion.meta["assumed"]["unit"].endswith("(given)")
    assert np.abs(item.motion.positions() - pos / 10.0).max() * 10 < FIT_TOL_MM
    mirrored = pos.copy()
    for a, b in ((range(5, 8), range(8, 11)), (range(11, 16), range(16, 21))):
        mirrored[:, list(a)], mirrored[:, list(b)] = pos[:, list(b)], pos[:, list(a)]
    np.save(tmp_path / "mirror.npy", mirrored)
    m = quiet_read(tmp_path / "mirror.npy", "kit").motion
    assert m.meta["kit_sides"].startswith("swapped") and np.abs(m.positions() - pos / 10.0).max() < 1e-3
    assert len(KIT_NAMES) == len(KIT_PARENTS) == 21


# --------------------------------------------------------------------------------------------------
# MDM results.npy
# --------------------------------------------------------------------------------------------------

def mdm_results(path: Path, num_samples: int = 3, num_repetitions: int = 2, tmax: int = 60, seed: int = 8,
                override: dict | None = None) -> dict:
    """A results.npy as MDM's sample/generate.py saves it."""
    n = num_samples * num_repetitions
    rng = np.random.default_rng(seed)
    motion = np.stack([smpl_clip(tmax, seed=seed + k).transpose(1, 2, 0) for k in range(n)]).astype(np.float32)
    lengths = rng.integers(min(20, tmax), tmax + 1, size=n).astype(np.int64)
    texts = [f"a person does thing {k % num_samples}" for k in range(n)]
    d = {"motion": motion, "text": texts, "lengths": lengths, "num_samples": num_samples,
         "num_repetitions": num_repetitions}
    d.update(override or {})
    np.save(path, d)
    return d


def test_mdm_results_one_member_per_sample_cropped(tmp_path):
    d = mdm_results(tmp_path / "results.npy")
    items, warns = caught(read_motions, tmp_path / "results.npy")
    assert any("read as mdm" in w for w in warns)
    assert [i.name for i in items] == [f"sample{s:02d}_rep{r:02d}" for r in range(2) for s in range(3)]
    for k, it in enumerate(items):
        L = int(d["lengths"][k])
        assert it.motion.n_frames == L and it.motion.fps == 20.0 and it.prompt == d["text"][k]
        want = d["motion"][k].transpose(2, 0, 1)[:L]
        assert np.abs(smpl22_joints_m(it.motion) - want).max() * 1000 < FIT_TOL_MM
        assert it.motion.meta["mdm"] == {"sample": k % 3, "repetition": k // 3, "num_samples": 3,
                                         "num_repetitions": 2}
    assert quiet_read(tmp_path / "results.npy", member="sample01_rep01").motion.n_frames == int(d["lengths"][4])
    with pytest.raises(InputError, match="holds 6 motions"):
        quiet_read(tmp_path / "results.npy")


def test_convert_mdm_results_into_a_folder(tmp_path, capsys):
    mdm_results(tmp_path / "results.npy", num_samples=2, num_repetitions=1)
    rc, out, err = cli(["convert", str(tmp_path / "results.npy"), str(tmp_path / "bvh"), "--to", "bvh"], capsys)
    assert rc == 0, err
    assert sorted(p.name for p in (tmp_path / "bvh").iterdir()) == ["sample00_rep00.bvh", "sample01_rep00.bvh"]


# --------------------------------------------------------------------------------------------------
# The fit, BVH and the command line
# --------------------------------------------------------------------------------------------------

def test_fit_error_is_reported_and_warns_above_a_centimetre(tmp_path, capsys):
    j = smpl_clip(60, seed=9)
    stretch = 1.0 + 0.4 * np.sin(np.linspace(0, 6, 60))[:, None]  # forearms and shins change length
    for a, b in ((18, 20), (19, 21), (4, 7), (5, 8)):
        j[:, b] = j[:, a] + (j[:, b] - j[:, a]) * stretch
    np.save(tmp_path / "drift.npy", j)
    item, warns = caught(read_motion, tmp_path / "drift.npy", "humanml3d")
    assert item.fit["mean_mm"] > 10.0 and item.fit["max_mm"] >= item.fit["mean_mm"]
    msg = [w for w in warns if "fitted rotations reproduce the joints" in w]
    assert len(msg) == 1 and f"{item.fit['mean_mm']:.1f} mm mean error" in msg[0] and "above 10 mm" in msg[0]
    rc, out, err = cli(["convert", str(tmp_path / "drift.npy"), str(tmp_path / "d.bvh"), "--json"], capsys)
    import json

    assert rc == 0 and json.loads(out)["fit_error_mm"]["mean_mm"] == pytest.approx(item.fit["mean_mm"])
    assert "warning:" in err and "mean error" in err
    np.save(tmp_path / "rigid.npy", smpl_clip(60, seed=9))
    _, warns = caught(read_motion, tmp_path / "rigid.npy", "humanml3d")
    assert not any("fitted rotations" in w for w in warns)


@pytest.mark.parametrize("units", ["cm", "m"])
def test_bvh_export_import_within_a_millimetre(tmp_path, units):
    from flowcore.motion.loading import load_motion

    np.save(tmp_path / "j.npy", processed(smpl_clip(60, seed=10)))
    m = quiet_read(tmp_path / "j.npy").motion
    info = write_motion(m, tmp_path / "o.bvh", units=units)
    assert info["units"] == units
    back = load_motion(tmp_path / "o.bvh", scale=100.0 if units == "m" else 1.0, up="y")
    assert back.n_frames == m.n_frames and back.fps == pytest.approx(20.0)
    assert np.abs(back.positions() - m.positions()).max() < 0.1  # cm: 1 mm
    assert np.abs(smpl22_joints_m(back) - smpl22_joints_m(m)).max() < 1e-3


def test_native_npz_round_trip(tmp_path):
    np.save(tmp_path / "j.npy", smpl_clip(30, seed=11))
    m = quiet_read(tmp_path / "j.npy").motion
    assert write_motion(m, tmp_path / "m.npz")["format"] == "flowreel-npz"
    item, warns = caught(read_motion, tmp_path / "m.npz")
    assert warns == [] and item.format == "flowreel-npz"
    # stored in float32: a 22-joint chain of <= 300 cm coordinates, a few roundings of 300 * 2^-24 cm each
    np.testing.assert_allclose(item.motion.positions(), m.positions(), atol=22 * 300 * F32, rtol=0)


def test_convert_between_formats_on_the_command_line(tmp_path, capsys):
    np.save(tmp_path / "012314.npy", processed(smpl_clip(40, seed=12)).astype(np.float32))
    rc, _, err = cli(["convert", str(tmp_path / "012314.npy"), str(tmp_path / "walk.bvh"), "--units", "m"], capsys)
    assert rc == 0 and "read as humanml3d" in err
    rc, _, err = cli(["convert", str(tmp_path / "walk.bvh"), str(tmp_path / "f.npy"), "--out-format",
                      "humanml3d-263", "--up", "y", "--scale", "100"], capsys)
    assert rc == 0, err
    assert np.load(tmp_path / "f.npy").shape == (40, 263)
    rc, _, err = cli(["convert", str(tmp_path / "f.npy"), str(tmp_path / "back.npy"), "--format", "humanml3d-263"],
                     capsys)
    assert rc == 0, err
    assert np.abs(np.load(tmp_path / "back.npy") - np.load(tmp_path / "012314.npy")).max() < 1e-3  # via BVH text


# --------------------------------------------------------------------------------------------------
# Hostile files: one line naming the file, what was found and what was expected; exit 2; earlier
# outputs intact; bounded time and memory (the same guards as tests/test_hostile.py)
# --------------------------------------------------------------------------------------------------

def refused(tmp_path: Path, src: Path, capsys, *extra: str, out: str = "out.bvh") -> str:
    """Convert `src` onto an existing output; assert exit 2, one error line naming the file, the output
    untouched. Returns the error line."""
    dst = tmp_path / out
    dst.write_bytes(b"earlier output")
    t = time.perf_counter()
    rc, _, err = cli(["convert", str(src), str(dst), *extra], capsys)
    assert time.perf_counter() - t < 30.0
    lines = errors_of(err)
    assert rc == 2 and len(lines) == 1 and f"error: {src}" in lines[0], err
    assert dst.read_bytes() == b"earlier output"
    return lines[0]


@pytest.mark.parametrize("arr,found", [
    (np.zeros((10, 23, 3), np.float32), "found a .npy array of shape [10, 23, 3], dtype <f4"),
    (np.zeros((10, 22), np.float32), "found a .npy array of shape [10, 22]"),
    (np.zeros((10, 22, 3), np.int64), "dtype <i8"),
    (np.zeros((0, 22, 3), np.float32), "[0, 22, 3]"),
])
def test_wrong_shape_or_dtype_names_found_and_expected(tmp_path, capsys, arr, found):
    np.save(tmp_path / "bad.npy", arr)
    line = refused(tmp_path, tmp_path / "bad.npy", capsys)
    assert found in line and "expected one of: humanml3d (HumanML3D joints .npy [T, 22, 3]" in line


@pytest.mark.parametrize("fmt,arr,msg", [
    ("humanml3d", np.zeros((10, 23, 3), np.float32), r"\[10, 23, 3\].*not \[T, 22, 3\]; expected HumanML3D joints"),
    ("humanml3d", np.array([["ab"] * 3] * 22 * 2).reshape(2, 22, 3), "dtype <U2.*expected a float array"),
    ("humanml3d", np.zeros((0, 22, 3), np.float32), "it has no frames"),
    ("humanml3d-263", np.zeros((10, 251), np.float32), r"not \[T, 263\]; expected HumanML3D features"),
    ("kit", np.zeros((10, 22, 3), np.float32), r"not \[T, 21, 3\]; expected KIT-ML joints"),
    ("mdm", np.zeros((3, 22, 3, 5), np.float32), "expected MDM's results.npy"),
    ("humanml3d", np.array([{"a": 1}], dtype=object), "pickled object array"),
])
def test_named_format_refuses_what_it_is_not(tmp_path, capsys, fmt, arr, msg):
    np.save(tmp_path / "bad.npy", arr, allow_pickle=True)
    import re

    line = refused(tmp_path, tmp_path / "bad.npy", capsys, "--format", fmt)
    assert re.search(msg, line), line


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf, 1e30])
def test_non_finite_or_absurd_values(tmp_path, capsys, value):
    j = smpl_clip(20, seed=13)
    j[7, 4, 1] = value
    np.save(tmp_path / "bad.npy", j)
    line = refused(tmp_path, tmp_path / "bad.npy", capsys)
    assert ("NaN or infinity (first at index [7, 4, 1])" in line) if not np.isfinite(value) else "1e+30" in line


def _lying_npy(path: Path, shape: tuple[int, ...], payload: bytes = b"\0" * 64) -> Path:
    with open(path, "wb") as f:
        np.lib.format.write_array_header_1_0(f, {"descr": "<f8", "fortran_order": False, "shape": shape})
        f.write(payload)
    return path


@pytest.mark.parametrize("shape,fmt,msg", [
    ((10 ** 8, 22, 3), "auto", "found a .npy array of shape [100000000, 22, 3]"),
    ((500_000, 263), "humanml3d-263", "(1003 MiB), beyond the 512 MiB limit for a motion file"),
    ((2 ** 40, 263), "humanml3d-263", "1099511627776 frames is beyond the 864000 accepted"),
    ((50_000, 22, 3), "auto", "is truncated: its header announces [50000, 22, 3]")])
def test_absurd_sizes_are_refused_from_the_header(tmp_path, capsys, shape, fmt, msg):
    p = _lying_npy(tmp_path / "huge.npy", shape)
    tracemalloc.start()
    try:
        line = refused(tmp_path, p, capsys, "--format", fmt)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert msg in line and peak < 32 << 20  # nothing of the announced size was allocated


def test_mdm_mismatched_lengths_texts_and_counts(tmp_path, capsys):
    cases = {
        "lengths": ({"lengths": np.array([10, 20, 30], np.int64)}, "lengths is [3] int64; expected 6 integers"),
        "long": ({"lengths": np.array([10, 20, 30, 40, 50, 61], np.int64)}, "lengths[5] is 61; expected 1..60"),
        "zero": ({"lengths": np.array([0, 20, 30, 40, 50, 60], np.int64)}, "lengths[0] is 0"),
        "texts": ({"text": ["a", "b"]}, "text must be 6 strings (one per motion), got 2"),
        "counts": ({"num_samples": 4}, "num_samples 4 x num_repetitions 2 = 8, but motion holds 6"),
        "keys": ({"motion": None}, "motion is NoneType; expected float [N, 22 or 21, 3, Tmax]"),
    }
    for name, (override, msg) in cases.items():
        p = tmp_path / f"{name}.npy"
        mdm_results(p, override=override)
        line = refused(tmp_path, p, capsys, out="dir")
        assert msg in line, (name, line)
    d = np.load(tmp_path / "texts.npy", allow_pickle=True).item()
    del d["lengths"]
    np.save(tmp_path / "nolen.npy", d)
    assert "results dict lacks ['lengths']" in refused(tmp_path, tmp_path / "nolen.npy", capsys, out="dir")


class _Payload:
    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


class _EvalPayload:
    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (eval, (f"open({str(self.marker)!r}, 'w').close()",))


@pytest.mark.parametrize("payload", [_Payload, _EvalPayload])
@pytest.mark.parametrize("where", ["in_dict", "whole"])
def test_pickle_payload_runs_nothing(tmp_path, capsys, payload, where):
    marker = tmp_path / "PWNED"
    p = tmp_path / "results.npy"
    obj = payload(marker)
    if where == "in_dict":
        d = mdm_results(tmp_path / "ok.npy")
        d["text"] = [obj] * 6
        np.save(p, d, allow_pickle=True)
    else:
        np.save(p, np.array(obj, dtype=object), allow_pickle=True)
    # the payload is real: numpy's own loader would run it
    line = refused(tmp_path, p, capsys, out="dir")
    assert "refused: the pickle asks for code outside numpy arrays and plain data" in line and "refused global" in line
    line = refused(tmp_path, p, capsys, "--format", "mdm", out="dir")
    assert "refused" in line
    assert not marker.exists()
    np.load(p, allow_pickle=True)  # control: the same file does run code through np.load
    assert marker.exists()


def _zip_bomb(path: Path, member: str, mib: int, chunk_mib: int = 16) -> Path:
    """A real .npz bomb, made fast: one compressed chunk of zeros (a full flush makes each copy
    independent) repeated, behind a stored local header and a correct central directory."""
    chunk = bytes(chunk_mib << 20)
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    block = c.compress(chunk) + c.flush(zlib.Z_FULL_FLUSH)
    n = mib // chunk_mib
    tail = c.flush(zlib.Z_FINISH)
    crc = 0
    for _ in range(n):
        crc = zlib.crc32(chunk, crc)
    csize, usize = len(block) * n + len(tail), len(chunk) * n
    name = member.encode()
    with open(path, "wb") as f:
        f.write(struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, 8, 0, 0, crc, csize, usize, len(name), 0) + name)
        for _ in range(n):
            f.write(block)
        f.write(tail)
        cd_at = f.tell()
        f.write(struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, 0, 8, 0, 0, crc, csize, usize, len(name),
                            0, 0, 0, 0, 0, 0) + name)
        cd_size = f.tell() - cd_at
        f.write(struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, 1, 1, cd_size, cd_at, 0))
    return path


@pytest.mark.parametrize("member,mib,msg", [("poses.npy", 640, "inflates to 640 MiB"),
                                            ("local_rot_quat.npy", 96, "compression ratio of")])
def test_npz_zip_bomb_is_refused_from_its_directory(tmp_path, capsys, member, mib, msg):
    p = _zip_bomb(tmp_path / "bomb.npz", member, mib)
    with zipfile.ZipFile(p) as z:  # a well-formed zip: it would inflate to `mib` MiB
        assert z.infolist()[0].file_size == mib << 20
        if mib < 128:
            assert z.testzip() is None  # CRCs and streams check out
    assert p.stat().st_size < (mib << 20) // 500
    tracemalloc.start()
    t = time.perf_counter()
    try:
        line = refused(tmp_path, p, capsys)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert msg in line and peak < 32 << 20 and time.perf_counter() - t < 10.0
    assert mib << 20 > MAX_BYTES or "zip bomb" in line


@pytest.mark.parametrize("name,content,msg", [
    ("clip.npy", b"HIERARCHY\nROOT Hips\n{\n", "found content starting b'HIERARCHY"),
    ("clip.npy", b"", "found an empty file"),
    ("clip.npy", b"\x93NUMPY\x01\x00garbage", "found a damaged .npy header"),
    ("clip.bvh", b"\x93NUMPY\x01\x00v\x00{'descr': '<f4'", "not a BVH file: expected 'HIERARCHY'"),
    ("clip.npz", b"\x93NUMPY\x01\x00", "not a readable .npz (zip) file"),
])
def test_wrong_format_for_the_suffix(tmp_path, capsys, name, content, msg):
    (tmp_path / name).write_bytes(content)
    line = refused(tmp_path, tmp_path / name, capsys, out="out.npz")
    assert msg in line, line


@settings(max_examples=int(os.environ.get("FLOWREEL_FORMAT_FUZZ_EXAMPLES", "60")), deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_fuzz_mutated_format_files_raise_only_input_errors(tmp_path_factory, data):
    """Bytes of valid HumanML3D / 263 / KIT / MDM files flipped, cut or extended: read_motions either
    reads them or raises InputError, in bounded time."""
    tmp = tmp_path_factory.mktemp("fuzz")
    seeds = _fuzz_seeds(tmp_path_factory)
    raw = bytearray(seeds[data.draw(st.integers(0, len(seeds) - 1))])
    for _ in range(data.draw(st.integers(1, 6))):
        op = data.draw(st.sampled_from(["flip", "cut", "grow", "poke"]))
        if op == "flip" and raw:
            i = data.draw(st.integers(0, min(len(raw) - 1, 400)))
            raw[i] ^= data.draw(st.integers(1, 255))
        elif op == "cut":
            raw = raw[: data.draw(st.integers(0, len(raw)))]
        elif op == "grow":
            raw += bytes(data.draw(st.binary(max_size=64)))
        elif raw:
            i = data.draw(st.integers(0, len(raw) - 1))
            raw[i] = data.draw(st.integers(0, 255))
    p = tmp / data.draw(st.sampled_from(["f.npy", "results.npy"]))
    p.write_bytes(bytes(raw))
    fmt = data.draw(st.sampled_from(["auto", "humanml3d", "humanml3d-263", "kit", "mdm"]))
    t = time.perf_counter()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            read_motions(p, fmt)
    except InputError as exc:
        assert str(exc).startswith(str(p)), exc
    assert time.perf_counter() - t < 5.0


_SEEDS: list[bytes] = []


def _fuzz_seeds(factory) -> list[bytes]:
    if not _SEEDS:
        d = factory.mktemp("seeds")
        np.save(d / "j.npy", smpl_clip(12, seed=14).astype(np.float32))
        np.save(d / "f.npy", H.features_from_joints(processed(smpl_clip(12, seed=14))).astype(np.float32))
        np.save(d / "k.npy", kit_clip_mm(12).astype(np.float32))
        mdm_results(d / "r.npy", num_samples=2, num_repetitions=1, tmax=12)
        _SEEDS.extend((d / n).read_bytes() for n in ("j.npy", "f.npy", "k.npy", "r.npy"))
        quiet_read(d / "j.npy")  # imports (torch: seconds on a busy machine) before any example is timed
    return _SEEDS


# --------------------------------------------------------------------------------------------------
# flowreel render (raster backend: no GL needed; tiny frames, a few of them)
# --------------------------------------------------------------------------------------------------

def test_render_mdm_results_writes_one_video_per_sample(tmp_path, capsys):
    pytest.importorskip("cv2")
    import imageio.v3 as iio

    mdm_results(tmp_path / "results.npy", num_samples=2, num_repetitions=1, tmax=12)
    np.save(tmp_path / "012314.npy", processed(smpl_clip(12, seed=15)).astype(np.float32))
    rc, out, err = cli(["render", str(tmp_path / "results.npy"), "--out", str(tmp_path / "vids") + "/",
                        "--backend", "raster", "--size", "96x64", "--frames", "0:3", "--quiet"], capsys)
    assert rc == 0, err
    vids = sorted(p.name for p in (tmp_path / "vids").iterdir() if p.suffix == ".mp4")
    assert vids == ["results_sample00_rep00.mp4", "results_sample01_rep00.mp4"], vids
    for v in vids:
        assert sum(1 for _ in iio.imiter(tmp_path / "vids" / v)) == 3
    rc, _, err = cli(["render", str(tmp_path / "012314.npy"), "--out", str(tmp_path / "one.mp4"), "--backend",
                      "raster", "--size", "96x64", "--frames", "0:3", "--quiet"], capsys)
    assert rc == 0 and "read as humanml3d" in err and (tmp_path / "one.mp4").is_file()
    # a hostile input: one line, exit 2, the earlier video intact
    before = (tmp_path / "one.mp4").read_bytes()
    np.save(tmp_path / "bad.npy", np.zeros((5, 23, 3), np.float32))
    rc, _, err = cli(["render", str(tmp_path / "bad.npy"), "--out", str(tmp_path / "one.mp4"), "--backend", "raster",
                      "--quiet"], capsys)
    assert rc == 2 and len(errors_of(err)) == 1 and "found a .npy array of shape [5, 23, 3]" in err
    assert (tmp_path / "one.mp4").read_bytes() == before
