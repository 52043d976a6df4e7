"""`flowreel convert` on real files: BVH -> npz -> BVH, folders, user maps, errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from flowcore.motion.bvh import read_bvh
from flowcore.cli.main import main
from flowcore.motion.loading import load_motion
from flowcore.motion.topology import load_map, source_rig

torch.set_num_threads(1)
REPO = Path(__file__).resolve().parents[1]


def test_bvh_npz_bvh_round_trip_preserves_positions(data_root: Path, bandai_files: list[Path], tmp_path: Path,
                                                     capsys: pytest.CaptureFixture) -> None:
    for src, rig in ((data_root / "mixamo" / "BigVegas" / "Running.bvh.gz", "mixamo"), (bandai_files[3], "bandai")):
        npz, bvh = tmp_path / f"{rig}.npz", tmp_path / f"{rig}.bvh"
        assert main(["convert", str(src), str(npz), "--topology", "flowreel22"]) == 0
        assert "22 joints" in capsys.readouterr().out
        assert main(["convert", str(npz), str(bvh), "--order", "YXZ", "--json"]) == 0
        manifest = json.loads(capsys.readouterr().out)
        assert manifest["output"] == str(bvh) and manifest["joints"] == 22
        # world positions of the written BVH equal the source rig's FK for every kept joint
        src_rig = source_rig(read_bvh(src), load_map(rig))
        _, src_pos = src_rig.fk()
        back = load_motion(bvh)
        pos = back.positions()
        for j, n in enumerate(back.skeleton.joint_names):
            if n in src_rig.names:
                assert np.abs(pos[:, j] - src_pos[:, src_rig.names.index(n)]).max() < 1e-4, (rig, n)
        assert read_bvh(bvh).joints[2].rotation_order == "YXZ"


def test_full_rig_and_fps(data_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    src = data_root / "mixamo" / "Goblin_m" / "Jazz Dancing.bvh.gz"
    out = tmp_path / "goblin.npz"
    assert main(["convert", str(src), str(out), "--fps", "30"]) == 0
    m = load_motion(out)
    full = read_bvh(src)
    assert m.skeleton.num_joints == len(full.joints)  # no topology: fingers and all
    # an explicit --fps covers the whole clip, both ends included (issue 22): 121 source intervals -> 61 + 1 last
    assert m.fps == 30 and m.n_frames == -(-(full.n_frames - 1) // 2) + 1


def test_folder_and_user_map(data_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    folder = tmp_path / "in"
    folder.mkdir()
    for name in ("Running", "Pointing"):
        os.symlink(data_root / "mixamo" / "Aj" / f"{name}.bvh.gz", folder / f"{name}.bvh.gz")
    (folder / "broken.bvh").write_text("HIERARCHY\nROOT Hips\n{\n OFFSET 0 0\n")
    user_map = tmp_path / "my_map.yaml"
    user_map.write_text(Path(load_map("mixamo").path).read_text())
    out = tmp_path / "out"
    rc = main(["convert", str(folder), str(out), "--topology-map", str(user_map), "--to", "bvh"])
    assert rc == 2  # one bad file
    manifest = json.loads((out / "manifest.json").read_text())
    assert len(manifest["converted"]) == 2 and manifest["converted"][0]["topology"] == "flowreel22"
    assert "broken.bvh:" in manifest["failed"][0]["error"]
    assert "failed" in capsys.readouterr().err
    assert sorted(p.name for p in out.glob("*.bvh")) == ["Pointing.bvh", "Running.bvh"]
    assert len(read_bvh(out / "Running.bvh").joints) == 22


def test_errors(tmp_path: Path, data_root: Path, capsys: pytest.CaptureFixture) -> None:
    bad = tmp_path / "bad.bvh"
    bad.write_text("HIERARCHY\nROOT Hips\n{\n\tOFFSET 0 0 zero\n")
    assert main(["convert", str(bad), str(tmp_path / "o.npz")]) == 2
    err = capsys.readouterr().err
    assert "bad.bvh:4" in err and "Traceback" not in err
    assert main(["convert", str(tmp_path / "missing.bvh"), str(tmp_path / "o.npz")]) == 2
    assert "missing.bvh: input not found" in capsys.readouterr().err
    src = data_root / "mixamo" / "Aj" / "Running.bvh.gz"
    assert main(["convert", str(src), str(tmp_path / "o.fbx")]) == 2
    assert "unsupported output type" in capsys.readouterr().err
    assert main(["convert", str(src), str(tmp_path / "o.npz"), "--topology", "nosuch"]) == 2
    assert "unknown topology 'nosuch'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["convert", str(src), str(tmp_path / "o.bvh"), "--order", "XXY"])
    assert not (tmp_path / "o.npz").exists()


def test_console_entry_point(data_root: Path, tmp_path: Path) -> None:
    """The real command line, in a fresh interpreter."""
    out = tmp_path / "k.npz"
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-m", "flowcore", "convert", str(data_root / "mixamo" / "Kaya" / "Idle.bvh.gz"),
                        str(out), "--topology", "flowreel22"], capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0, r.stderr
    assert out.is_file() and load_motion(out).skeleton.name == "Kaya"
    r = subprocess.run([sys.executable, "-m", "flowcore", "convert", "--help"], capture_output=True, text=True,
                       env=env, timeout=60)
    assert r.returncode == 0 and "--topology-map" in r.stdout
