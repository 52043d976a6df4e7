"""The raster backend (renderer/raster*.py: numpy + OpenCV, no GL) against the GL engine on real EGL:
same picture (SSIM), joints at the same pixels, occlusion, feet meeting their shadow at y = 0, the
backend choice, and what records say about who drew a clip (RenderResult, check-render JUnit)."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from devkit.synthetic import walking_character
from renderer import FrameStream, RenderSettings, Scene, render_video
from renderer.backend import choose_render_backend, is_software_gl

pytestmark = [pytest.mark.gl, pytest.mark.usefixtures("gl")]

REPO = Path(__file__).resolve().parents[1]
GOLDEN = REPO / "tests" / "golden"
BANDAI_CLIP = "dataset-2_walk_normal_001.bvh.gz"
SIZE = 512
PLAIN = RenderSettings(width=SIZE, height=SIZE, show_frame_counter=False, show_labels=False)


def _frames(scene: Scene, settings: RenderSettings, ks: list[int]) -> dict[str, list[np.ndarray]]:
    out = {}
    for be in ("gl", "raster"):
        with FrameStream(scene, settings.replace(backend=be)) as fs:
            assert fs.backend.platform == ("raster" if be == "raster" else fs.backend.platform)
            out[be] = [fs.frame(k) for k in ks]
    return out


def _ssim(a: np.ndarray, b: np.ndarray) -> float:
    from skimage.metrics import structural_similarity

    return float(structural_similarity(a, b, channel_axis=2, data_range=255))


def _bandai(data_root: Path):
    from flowcore.batch.character import motion_to_character
    from flowcore.cli.render import load_motion_checked

    clip = data_root / "bandai2" / "data" / BANDAI_CLIP
    if not clip.is_file():
        pytest.skip(f"{clip} not found")
    m = load_motion_checked(str(clip))
    return m, motion_to_character


@pytest.mark.parametrize("style", ["stick", "mannequin"])
def test_raster_matches_gl_on_the_synthetic_walk(style):
    ch = dataclasses.replace(walking_character(n_frames=60, label="w"), style=style)
    fr = _frames(Scene([ch]), PLAIN, [9, 30, 50])
    for a, b in zip(fr["gl"], fr["raster"]):
        assert _ssim(a, b) >= 0.9


@pytest.mark.data
@pytest.mark.parametrize("style", ["stick", "mannequin"])
def test_raster_matches_gl_on_a_real_clip(data_root, style):
    m, to_char = _bandai(data_root)
    ch = to_char(m, label="bandai", style=style)
    fr = _frames(Scene([ch], caption="a person walks"), RenderSettings(width=SIZE, height=SIZE), [40, 130])
    for a, b in zip(fr["gl"], fr["raster"]):
        assert _ssim(a, b) >= 0.9


@pytest.mark.data
@pytest.mark.parametrize("projection", ["perspective", "orthographic"])
def test_look_ahead_draws_what_one_frame_at_a_time_draws(projection):
    """FrameStream hands the raster engine 16 frames at a time (renderer/raster_batch.py: shapes,
    contact discs and shadows of all of them in one vectorised pass, each record with its own
    frame's camera); drawing each DrawList alone must give the same pixels, under a moving follow
    camera, with a ghost character and contact discs."""
    walk = walking_character(n_frames=40, label="w")
    ghost = dataclasses.replace(walking_character(n_frames=40, label="g"), opacity=0.5,
                                positions=walking_character(n_frames=40).positions + np.array([60.0, 0.0, -30.0]))
    s = PLAIN.replace(backend="raster", projection=projection, camera="follow")
    with FrameStream(Scene([walk, ghost]), s, text=False) as fs:
        ahead = [fs.frame(k) for k in range(fs.n_frames)]           # prepared 16 at a time
        assert fs.engine.ahead > 1 and not [k for k in fs.engine._ahead if k[0] == fs._token]  # all drawn
        alone = []
        for k in range(fs.n_frames):
            dl = dataclasses.replace(fs.draw_list(k), source=None)   # no look-ahead for this one
            alone.append(fs.engine.render(dl))
    for k, (a, b) in enumerate(zip(ahead, alone)):
        assert np.array_equal(a, b), f"frame {k}: {np.abs(a.astype(int) - b).max()} levels apart"
    # and the discs and the ghost were there to compare: the ghost's pixels differ from the walk-only picture
    with FrameStream(Scene([walk]), s, text=False) as one:
        assert not np.array_equal(one.frame(20), ahead[20])
        token, engine = one._token, one.engine
    assert not [k for k in engine._ahead if k[0] == token]          # a closed stream leaves nothing behind


def test_raster_against_the_project_goldens(data_root):
    """The GL goldens of tests/golden, drawn by the raster backend with the same reference settings."""
    from PIL import Image

    from renderer.golden import REFERENCE_SETTINGS, compare_images

    m, to_char = _bandai(data_root)
    cases = {"dataset-2_walk_normal_001": Scene([to_char(m, label="x")]),
             "synthetic_walk": Scene([walking_character(n_frames=60, label="synthetic")])}
    for name, scene in cases.items():
        with FrameStream(scene, REFERENCE_SETTINGS.replace(backend="raster")) as fs:
            for path in sorted(GOLDEN.glob(f"{name}_f*.png")):
                k = int(path.stem.rsplit("_f", 1)[1])
                golden = np.asarray(Image.open(path).convert("RGB"))
                assert compare_images(fs.frame(k), golden)["ssim"] >= 0.9, path.name


def _blob_centre(img: np.ndarray, rgb: np.ndarray) -> np.ndarray | None:
    """Centroid (x, y pixel centres) of the pixels within 40 levels of `rgb`."""
    sel = np.abs(img.astype(int) - rgb).max(axis=2) < 40
    ys, xs = np.nonzero(sel)
    return None if len(xs) < 4 else np.array([xs.mean() + 0.5, ys.mean() + 0.5])


def test_joints_land_on_the_same_pixels():
    """Flat colours, bones too thin to draw: each end joint is one red disc; its centre in the GL
    frame, in the raster frame and by Camera.project agree within 1 px."""
    base = walking_character(n_frames=40, label="j")
    leaves = [j for j in range(base.n_joints) if j not in set(np.asarray(base.parents).tolist())]
    s = PLAIN.replace(shading="flat", floor=False, shadows=False, trail=False, contact_markers=False,
                      bone_radius=1e-3)
    red = np.array([230, 20, 20])
    checked = 0
    for j in leaves:
        cols = np.full((base.n_joints, 3), 0.5)
        cols[j] = red / 255.0
        ch = dataclasses.replace(base, joint_colors=cols)
        fr = _frames(Scene([ch]), s, [20])
        with FrameStream(Scene([ch]), s.replace(backend="raster")) as fs:
            px, _ = fs.cameras[20].project(fs.prepared.characters[0].positions[20, j], SIZE, SIZE)
        g, r = _blob_centre(fr["gl"][0], red), _blob_centre(fr["raster"][0], red)
        if g is None:      # hidden behind the body in this pose
            continue
        assert r is not None
        assert np.abs(g - r).max() <= 1.0 and np.abs(r - px).max() <= 1.0
        checked += 1
    assert checked >= 3


def test_an_arm_behind_the_body_is_hidden():
    """Side view of a mannequin, arms in their own flat colours: where GL shows the torso over the
    far arm, the raster frame shows the torso too (instances drawn far to near)."""
    base = dataclasses.replace(walking_character(n_frames=40, label="o"), style="mannequin")
    names = list(base.joint_names)
    sides = base.side_labels()
    cols = np.full((base.n_joints, 3), 0.45)
    arm = np.array([("arm" in n.lower() or "hand" in n.lower()) for n in names])
    cols[arm & (sides == "L")] = (0.9, 0.1, 0.1)
    cols[arm & (sides == "R")] = (0.1, 0.1, 0.9)
    ch = dataclasses.replace(base, joint_colors=cols)
    s = PLAIN.replace(shading="flat", floor=False, shadows=False, trail=False, camera="fixed",
                      azimuth_deg=90.0, elevation_deg=0.0)
    fr = _frames(Scene([ch]), s, [5, 20])
    hidden_somewhere = False
    for g, r in zip(fr["gl"], fr["raster"]):
        for col in ((230, 26, 26), (26, 26, 230)):
            mg = np.abs(g.astype(int) - col).max(axis=2) < 30
            mr = np.abs(r.astype(int) - col).max(axis=2) < 30
            # the same arm pixels are visible: at most a few px differ along the outlines
            assert (mg ^ mr).sum() <= 0.15 * max(mg.sum(), 1) + 40
        # one arm is the far one: GL shows less of it than of the near one, and so does raster
        gl_counts = [int((np.abs(g.astype(int) - c).max(axis=2) < 30).sum()) for c in ((230, 26, 26), (26, 26, 230))]
        ra_counts = [int((np.abs(r.astype(int) - c).max(axis=2) < 30).sum()) for c in ((230, 26, 26), (26, 26, 230))]
        assert np.argmin(gl_counts) == np.argmin(ra_counts)
        hidden_somewhere |= min(gl_counts) < 0.6 * max(gl_counts)
    assert hidden_somewhere


def test_feet_meet_their_shadow_on_the_floor():
    """At a contact frame the foot's lowest pixels and the floor shadow meet at the projected
    floor point under the foot (y = 0): the shadow mask (frame with shadows darker than without)
    and the figure mask (flat figure on no floor) both reach within 3 px of it."""
    ch = walking_character(n_frames=60, label="f")
    k = int(np.nonzero(ch.contacts.any(axis=1))[0][len(np.nonzero(ch.contacts.any(axis=1))[0]) // 2])
    s = PLAIN.replace(backend="raster", trail=False, contact_markers=False, floor_y=0.0)
    with FrameStream(Scene([ch]), s) as fs:
        lit = fs.frame(k)
        cam = fs.cameras[k]
        pos = fs.prepared.characters[0].positions[k]
        foot = int(np.argmin(pos[:, 1]))
        contact, _ = cam.project(np.array([pos[foot, 0], 0.0, pos[foot, 2]]), SIZE, SIZE)
    with FrameStream(Scene([ch]), s.replace(shadows=False)) as fs:
        bare = fs.frame(k)
    with FrameStream(Scene([ch]), s.replace(floor=False, shadows=False, shading="flat", background=(1, 1, 1))) as fs:
        figure = fs.frame(k).min(axis=2) < 250
    shadow = (bare.astype(int) - lit.astype(int)).max(axis=2) > 8
    shadow &= ~figure
    yy, xx = np.mgrid[:SIZE, :SIZE]
    near = np.hypot(xx + 0.5 - contact[0], yy + 0.5 - contact[1]) <= 3.0
    assert (figure & near).any() and (shadow & near).any()
    # nothing of the figure below the floor line under the foot
    col = int(contact[0])
    assert not figure[int(contact[1]) + 4:, max(0, col - 1):col + 2].any()


def test_backend_choice(monkeypatch):
    monkeypatch.delenv("FLOWREEL_RENDER_BACKEND", raising=False)
    assert choose_render_backend("raster", ["stick", "mannequin"]) == ("raster", None)
    assert choose_render_backend("gl", ["stick"]) == ("gl", None)
    kind, note = choose_render_backend("raster", ["stick", "mesh"])
    assert kind == "gl" and "mesh" in note
    assert choose_render_backend("auto", ["mesh"]) == ("gl", None)
    assert choose_render_backend("auto", ["stick"], platform="osmesa") == ("gl", None)
    from renderer.backend import get_backend

    gl = get_backend("auto")
    want = "raster" if is_software_gl(gl.renderer, gl.platform) else "gl"
    assert choose_render_backend("auto", ["stick", "mannequin"]) == (want, None)
    assert is_software_gl("llvmpipe (LLVM 15.0.6, 256 bits)", "egl")
    assert not is_software_gl("NVIDIA H100 80GB HBM3/PCIe/SSE2", "egl")
    monkeypatch.setenv("FLOWREEL_RENDER_BACKEND", "gl")
    assert choose_render_backend("auto", ["stick"]) == ("gl", None)
    with pytest.raises(Exception, match="backend"):
        RenderSettings(backend="vulkan").checked()


def test_render_result_says_who_drew_it(tmp_path):
    ch = walking_character(n_frames=12, label="r")
    res = render_video(Scene([ch]), RenderSettings(width=128, height=128, backend="raster"), tmp_path / "a.mp4")
    assert res.backend == "raster" and res.to_dict()["backend"] == "raster" and res.frames == 12
    res = render_video(Scene([ch]), RenderSettings(width=128, height=128, backend="gl"), tmp_path / "b.mp4")
    assert res.to_dict()["backend"] == "gl"


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "flowcore", *args], capture_output=True, text=True, timeout=600,
                          cwd=REPO)


@pytest.mark.data
def test_check_render_raster_goldens_and_junit(data_root, tmp_path):
    """Raster goldens: --update records the backend, a re-check draws with it and passes (the raster
    path is deterministic); a perturbed check fails, with JUnit failures naming the diff images."""
    clip = data_root / "bandai2" / "data" / BANDAI_CLIP
    if not clip.is_file():
        pytest.skip(f"{clip} not found")
    g = tmp_path / "golden"
    r = _cli("check-render", str(clip), "--golden", str(g), "--backend", "raster", "--update", "--frames", "10,60",
             "--report", str(tmp_path / "u"))
    assert r.returncode == 0, r.stdout + r.stderr
    assert json.loads((g / "goldens.json").read_text()) == {"backend": "raster"}
    junit = tmp_path / "ok.xml"
    r = _cli("check-render", str(clip), "--golden", str(g), "--frames", "10,60", "--report", str(tmp_path / "ok"),
             "--junit", str(junit))
    assert r.returncode == 0, r.stdout + r.stderr
    rep = json.loads((tmp_path / "ok" / "check-render.json").read_text())
    assert rep["gl"]["platform"] == "raster" and all(i["ssim"] == 1.0 for i in rep["images"])
    suite = ET.parse(junit).getroot()
    assert suite.tag == "testsuite" and suite.get("tests") == "2" and suite.get("failures") == "0"
    assert [c.get("name") for c in suite.iter("testcase")] == ["frame 10", "frame 60"]
    r = _cli("check-render", str(clip), "--golden", str(g), "--frames", "10,60", "--report", str(tmp_path / "bad"),
             "--azimuth", "38", "--junit", str(tmp_path / "bad.xml"))
    assert r.returncode == 1
    suite = ET.parse(tmp_path / "bad.xml").getroot()
    fails = [c.find("failure") for c in suite.iter("testcase") if c.find("failure") is not None]
    assert fails and all("diff: " in f.text and Path(f.text.split("diff: ")[1].split("\n")[0]).is_file()
                         for f in fails)
