"""Motion, the .npz motion file and BVH import/export on real clips."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from flowcore.motion.bvh import read_bvh
from flowcore.base.errors import InputError
from flowcore.motion.motion import FORMAT_VERSION, NPZ_KEYS, Motion, save_motion
from flowcore.motion.loading import load_motion
from flowcore.motion.topology import default_skeleton, source_rig

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def mixamo_clip(data_root: Path) -> Path:
    return data_root / "mixamo" / "Kaya" / "Jazz Dancing.bvh.gz"


@pytest.fixture(scope="module")
def bandai_clip(bandai_files: list[Path]) -> Path:
    return next(f for f in bandai_files if "_walk_normal_" in f.name)


def _full_fk(path: Path) -> tuple[list[str], np.ndarray]:
    rig = source_rig(read_bvh(path))
    return rig.names, rig.fk()[1]


def test_npz_round_trip_and_keys(mixamo_clip: Path, tmp_path: Path) -> None:
    m = load_motion(mixamo_clip, topology="flowreel22")
    m.meta["prompts"] = ["a person dances jazz", "jazz ünïcode"]
    out = tmp_path / "m.npz"
    save_motion(m, out)
    assert [p.name for p in tmp_path.iterdir()] == ["m.npz"]  # atomic: no temp file left
    with np.load(out, allow_pickle=False) as z:  # readable without pickles
        assert set(NPZ_KEYS) <= set(z.files)
        J, T = m.skeleton.num_joints, m.n_frames
        assert z["positions"].shape == (T, J, 3) and z["positions"].dtype == np.float32
        assert z["local_rot_quat"].shape == (T, J, 4) and z["contacts"].dtype == bool
        assert list(z["joint_names"]) == list(m.skeleton.joint_names)
        assert int(z["format_version"]) == FORMAT_VERSION
        assert json.loads(str(z["meta"]))["prompts"][1] == "jazz ünïcode"
        assert np.abs(z["positions"] - m.positions()).max() < 1e-3
    back = load_motion(out)
    assert back.skeleton == m.skeleton and back.fps == m.fps and back.meta == m.meta
    assert np.array_equal(back.contacts, m.contacts)
    assert np.abs(back.positions() - m.positions()).max() < 1e-4  # float32 quaternions
    # asking for the topology it is on is fine; another joint set is refused
    load_motion(out, topology="flowreel22")
    full = tmp_path / "full.npz"
    load_motion(mixamo_clip).save(full)
    with pytest.raises(InputError, match=r"full\.npz: motion is on joints.*convert its source BVH"):
        load_motion(full, topology="flowreel22")


def test_full_rig_import_matches_fk(mixamo_clip: Path, bandai_clip: Path) -> None:
    for path in (mixamo_clip, bandai_clip):
        m = load_motion(path)
        names, pos = _full_fk(path)
        idx = [names.index(n) for n in m.skeleton.joint_names]
        assert np.abs(m.positions() - pos[:, idx]).max() < 1e-6
        assert m.meta["topology"] is None and m.meta["rig"] in ("mixamo", "bandai")
    b = load_motion(bandai_clip)
    assert "joint_Root" not in b.skeleton.joint_names and b.skeleton.num_joints == 21  # static root dropped
    assert b.fps == 30.0  # "Frame Time: 0.0333333" is 30 fps
    assert b.meta["tpose"].startswith("constructed")  # same T-pose as the flowreel22 version
    assert load_motion(mixamo_clip).skeleton.name == "Kaya"


def test_topology_import_matches_fk(mixamo_clip: Path, bandai_clip: Path) -> None:
    for path in (mixamo_clip, bandai_clip):
        m = load_motion(path, topology="flowreel22")
        assert m.skeleton.num_joints == 22 and m.meta["topology"] == "flowreel22"
        names, pos = _full_fk(path)
        rig = m.meta["rig"]
        from flowcore.motion.topology import load_map

        tmap = load_map(rig)
        canon = [tmap.canonical_name(n) for n in names]
        for j, n in enumerate(m.skeleton.joint_names):
            if n in canon:
                assert np.abs(m.positions()[:, j] - pos[:, canon.index(n)]).max() < 1e-4, (path.name, n)


def test_bvh_export_round_trip(bandai_clip: Path, tmp_path: Path) -> None:
    m = load_motion(bandai_clip, topology="flowreel22")
    for order in ("ZXY", "XYZ"):
        out = tmp_path / f"m_{order}.bvh"
        save_motion(m, out, order=order)
        bvh = read_bvh(out)
        assert bvh.joints[1].rotation_order == order and len(bvh.joints[0].channels) == 6
        back = load_motion(out)  # a flowreel-written BVH: zero rotation is the T-pose
        assert back.skeleton.joint_names == m.skeleton.joint_names
        assert np.abs(back.positions() - m.positions()).max() < 1e-4
        assert np.allclose(back.skeleton.offsets, m.skeleton.offsets, atol=1e-5)
    gz = tmp_path / "m.bvh.gz"
    save_motion(m, gz)
    assert np.abs(load_motion(gz).positions() - m.positions()).max() < 1e-4


def test_identity_is_the_tpose() -> None:
    sk = default_skeleton()
    T = 3
    m = Motion(sk, np.broadcast_to(np.eye(3), (T, sk.num_joints, 3, 3)), np.tile([0.0, 90.0, 0.0], (T, 1)), 30.0)
    assert np.allclose(m.positions()[1], sk.rest_positions() + [0, 90, 0])
    assert m.duration == pytest.approx(0.1)


def test_resampling(mixamo_clip: Path) -> None:
    m = load_motion(mixamo_clip, topology="flowreel22")
    assert m.fps == 60.0
    half = m.resampled(30.0)
    assert half.fps == 30.0 and half.n_frames == (m.n_frames - 1) // 2 + 1
    # frame k at 30 fps is frame 2k at 60 fps exactly; contacts recomputed
    assert np.abs(half.positions() - m.positions()[::2][: half.n_frames]).max() < 1e-6
    assert half.contacts is not None and half.contacts.shape == (half.n_frames, 4)
    up = m.resampled(120.0)
    assert up.n_frames == 2 * (m.n_frames - 1) + 1
    assert np.abs(up.positions()[::2] - m.positions()).max() < 1e-6
    mid = up.positions()[1::2]
    avg = 0.5 * (m.positions()[:-1] + m.positions()[1:])
    assert np.abs(mid - avg).max() < 1.0  # in-between frames lie between their neighbours


def test_bad_motion_files(tmp_path: Path, mixamo_clip: Path) -> None:
    with pytest.raises(InputError, match="not found"):
        load_motion(tmp_path / "none.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip at all")
    with pytest.raises(InputError, match=r"junk\.npz: not a readable"):
        load_motion(junk)
    partial = tmp_path / "partial.npz"
    np.savez(partial, positions=np.zeros((2, 3, 3)))
    with pytest.raises(InputError, match=r"partial\.npz: not a flowreel motion file: missing keys"):
        load_motion(partial)
    # an object array (would need pickle) is refused, never unpickled
    m = load_motion(mixamo_clip, topology="flowreel22")
    good = tmp_path / "good.npz"
    m.save(good)
    with np.load(good) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["meta"] = np.array([{"evil": 1}], dtype=object)
    evil = tmp_path / "evil.npz"
    np.savez(evil, **arrays)
    with pytest.raises(InputError, match="evil.npz"):
        load_motion(evil)
    # inconsistent shapes
    arrays = {k: v for k, v in np.load(good).items()}
    arrays["local_rot_quat"] = arrays["local_rot_quat"][:, :5]
    bad = tmp_path / "bad.npz"
    np.savez(bad, **arrays)
    with pytest.raises(InputError, match=r"bad\.npz: inconsistent motion file.*local_rot_quat"):
        load_motion(bad)
    with pytest.raises(InputError, match="unsupported motion file type"):
        load_motion(tmp_path / "x.fbx")
    with pytest.raises(ValueError, match="JSON"):
        Motion(m.skeleton, m.local_rot, m.root_pos, m.fps, {"x": object()}).save(tmp_path / "nj.npz")
    assert not (tmp_path / "nj.npz").exists()
    assert zipfile.is_zipfile(good)
