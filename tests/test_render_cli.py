"""`flowreel render` end to end: real BVH and .npz motion files in, decodable videos and manifests
out; exit codes and messages for unreadable inputs, impossible sizes and missing GL."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from renderer.encode import probe_video

REPO = Path(__file__).parents[1]
CLIP = "dataset-2_walk_normal_001.bvh.gz"
pytestmark = pytest.mark.gl


def flowreel(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "flowcore", *args], capture_output=True, text=True, timeout=600,
                          cwd=REPO, env={**os.environ, **(env or {})})


@pytest.fixture(scope="module")
def clip(data_root) -> Path:
    p = data_root / "bandai2" / "data" / CLIP
    if not p.is_file():
        pytest.skip(f"{p} not found")
    return p


@pytest.mark.data
def test_render_bvh_to_mp4_with_poster_and_manifest(clip, tmp_path):
    r = flowreel("render", str(clip), "--out", str(tmp_path), "--size", "160x120", "--frames", "0:45", "--poster",
                 "--caption", "a person walks", "--quiet")
    assert r.returncode == 0, r.stderr
    video = tmp_path / "dataset-2_walk_normal_001.mp4"
    info = probe_video(video)
    assert (info["codec"], info["pix_fmt"], info["width"], info["height"], info["frames"]) == (
        "h264", "yuv420p", 160, 120, 45)
    assert info["fps"] == pytest.approx(30.0)
    assert (tmp_path / "dataset-2_walk_normal_001.poster.png").is_file()
    m = json.loads((tmp_path / "render.json").read_text())
    assert m["outputs"][0]["frames"] == 45 and m["gl"]["platform"] in ("egl", "osmesa")
    assert str(video) in r.stdout


@pytest.mark.data
def test_render_npz_grid_of_two_motions(clip, tmp_path):
    from flowcore.motion.motion import save_motion
    from flowcore.motion.loading import load_motion

    m = load_motion(clip, topology="flowreel22")
    npz = tmp_path / "walk22.npz"
    save_motion(m, npz)
    out = tmp_path / "cmp.mp4"
    r = flowreel("render", str(clip), str(npz), "--layout", "grid", "--labels", "bandai rig,flowreel22",
                 "--size", "128x96", "--frames", "0:20", "--out", str(out), "--quiet")
    assert r.returncode == 0, r.stderr
    info = probe_video(out)
    assert info["ok"] and info["width"] == 256 and info["frames"] == 20
    assert json.loads(out.with_suffix(".json").read_text())["outputs"][0]["kind"] == "grid"


@pytest.mark.data
def test_filmstrip_and_thumbnail_outputs(clip, tmp_path):
    r = flowreel("render", str(clip), "--out", str(tmp_path / "walk.gif"), "--size", "96", "--frames", "0:60",
                 "--filmstrip", "--poses", "4", "--quiet")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "walk.gif").is_file()
    assert (tmp_path / "walk.filmstrip.png").is_file() and (tmp_path / "walk.filmstrip.pdf").is_file()


def test_unreadable_inputs_exit_2_naming_the_file(tmp_path):
    r = flowreel("render", str(tmp_path / "nope.bvh"), "--out", str(tmp_path))
    assert r.returncode == 2 and "nope.bvh" in r.stderr and "no such" in r.stderr
    bad = tmp_path / "broken.bvh"
    bad.write_text("HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0 zero\n")
    r = flowreel("render", str(bad), "--out", str(tmp_path))
    assert r.returncode == 2 and "broken.bvh" in r.stderr
    r = flowreel("render", str(bad), "--out", str(tmp_path / "x.avi"))
    assert r.returncode == 2 and ".avi" in r.stderr
    r = flowreel("render", str(bad), "--out", str(tmp_path), "--colors", "notacolour")
    assert r.returncode == 2 and "notacolour" in r.stderr


def test_impossible_sizes(tmp_path):
    r = flowreel("render", "x.bvh", "--out", str(tmp_path), "--size", "0")
    assert r.returncode == 2 and "size" in r.stderr
    r = flowreel("render", "x.bvh", "--out", str(tmp_path), "--size", "big")
    assert r.returncode == 2 and "size" in r.stderr


@pytest.mark.data
def test_huge_size_is_capped_with_a_note(clip, tmp_path):
    out = tmp_path / "wide.mp4"
    r = flowreel("render", str(clip), "--out", str(out), "--size", "5000x100", "--frames", "0:2", "--aa", "none",
                 "--quiet")
    assert r.returncode == 0, r.stderr
    assert "cap" in r.stderr and "4096x82" in r.stderr
    info = probe_video(out)
    assert (info["width"], info["height"]) == (4096, 82)


@pytest.mark.data
def test_missing_gl_exits_3_and_names_the_packages(clip, tmp_path):
    env = {"FLOWREEL_EGL_LIBRARY": str(tmp_path / "libEGL.so.1"),
           "FLOWREEL_OSMESA_LIBRARY": str(tmp_path / "libOSMesa.so.8")}
    r = flowreel("render", str(clip), "--out", str(tmp_path), "--frames", "0:2", env=env)
    assert r.returncode == 3
    assert "libegl1" in r.stderr and "libosmesa6" in r.stderr
    r = flowreel("render", str(clip), "--out", str(tmp_path), "--frames", "0:2", "--platform", "osmesa", "--quiet",
                 env={"FLOWREEL_EGL_LIBRARY": env["FLOWREEL_EGL_LIBRARY"]})
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "render.json").read_text())["gl"]["platform"] == "osmesa"


def test_help_lists_the_options():
    r = flowreel("render", "--help")
    assert r.returncode == 0
    for opt in ("--size", "--fps", "--camera", "--shadows", "--no-shadows", "--filmstrip", "--platform", "--layout"):
        assert opt in r.stdout
    assert flowreel("check-render", "--help").returncode == 0


@pytest.mark.data
def test_user_mesh_is_skinned_to_a_bvh(clip, tmp_path):
    import numpy as np
    from PIL import Image

    from flowcore.batch.character import motion_to_character

    from flowcore.cli.render import load_motion_checked
    from renderer.skinning import mannequin_mesh

    m = load_motion_checked(str(clip))
    ch = motion_to_character(m)
    mesh = mannequin_mesh(ch.rest_positions, ch.parents, ch.joint_names, ch.side_labels(), m.skeleton.height())
    obj = tmp_path / "body.obj"
    mesh.export(obj)
    for extra, name in (([], "stick.png"), (["--mesh", str(obj), "--mesh-fit", "none"], "mesh.png")):
        r = flowreel("render", str(clip), "--out", str(tmp_path / name), "--frames", "100:101", "--size", "192",
                     "--no-floor", "--no-shadows", "--background", "#000000", "--no-counter", *extra)
        assert r.returncode == 0, r.stderr
    stick = np.asarray(Image.open(tmp_path / "stick.png").convert("L"))[:150] > 40   # above the label
    body = np.asarray(Image.open(tmp_path / "mesh.png").convert("L"))[:150] > 40
    assert body.sum() > 1.4 * stick.sum(), "the skinned body covers more than the stick figure"
    assert (stick & body).sum() > 0.8 * stick.sum(), "and it is where the skeleton is"


@pytest.mark.parametrize("torch_first", [False, True])
def test_set_threads_reaches_torch_whether_or_not_it_is_imported_yet(torch_first):
    """set_threads does not import torch (1.8 s of a Slurm member's start); torch then starts with
    that many intra-op threads, and one already imported is set directly."""
    code = ("import sys\n" + ("import torch\n" if torch_first else "") +
            "from flowcore.cli.common import set_threads\nset_threads(1)\n"
            "print('torch' in sys.modules)\nimport torch\nprint(torch.get_num_threads())\n")
    env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True).stdout.split()
    assert out == [str(torch_first), "1"]
