"""The comparison page's 3D viewer (renderer/templates/assets/viewer.js): the per-clip joint data files that
renderer/report.py writes, the runner handing each clip's joints to the page, and the viewer in
the real Debian chromium from file://: it draws (the WebGL canvas is not blank: the floor grid and a
coloured figure), follows the row's scrubber and playing videos frame by frame, orbits and zooms
with the mouse, shows one scale per row (the smaller character is smaller on screen), makes no
request other than file:// and logs no error."""

from __future__ import annotations

import base64
import io
import json
import os
import re
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from devkit import synthetic
from devkit.browser import find_chromium
from devkit.devtools import Chromium
from renderer import report

REPO = Path(__file__).resolve().parents[1]
DATA_ROOT = Path(os.environ.get("FLOWREEL_DATA_ROOT", REPO.parent / "shared" / "data"))
EVIL = "</script><b>x"
VFPS = 30.0
BG = np.array([237, 240, 245])  # the viewer's clear colour (0.93, 0.94, 0.96)

from video_helpers import write_h264  # noqa: E402  (tests/video_helpers.py, real H.264 test media)

needs_chromium = pytest.mark.skipif(find_chromium() is None, reason="Debian chromium is not installed")


def load_motion_file(path: Path) -> tuple[str, dict]:
    """(key, data) of a viewer data file `window.FLOWREEL_MOTIONS["key"] = {...};`."""
    text = path.read_text()
    m = re.search(r'window\.FLOWREEL_MOTIONS\["([0-9a-f]{16})"\] = (\{.*\});\s*$', text, re.S)
    assert m, text[:200]
    return m.group(1), json.loads(m.group(2))


def motion3d(d: dict, scale: float = 1.0, lift: float = 0.0, color=None) -> report.Motion3D:
    p = np.asarray(d["positions"], np.float64) * scale
    p[..., 1] += lift
    return report.Motion3D(positions=p, parents=d["parents"], fps=float(d["fps"]),
                           joint_names=d.get("joint_names"), color=color)


# ------------------------------------------------------------------------------------------------
# data files and page (no browser)
# ------------------------------------------------------------------------------------------------

def test_data_files_hold_the_joints_rounded_and_no_user_text(tmp_path):
    walk = synthetic.walk(45)
    floating = motion3d(walk, lift=24.0)  # 24 cm above the floor: must stay there (the floor is y = 0)
    clips = [report.Clip(label=EVIL, prompt=EVIL, video="a.mp4", frames=45, motion3d=motion3d(walk)),
             report.Clip(label="child", video="b.mp4", frames=45, motion3d=motion3d(walk, scale=0.6)),
             report.Clip(label="no joints", video="c.mp4", frames=45)]
    rows = [report.Row("r0", clips), report.Row("r1", [report.Clip(label="float", motion3d=floating), None, None])]
    report.copy_assets(tmp_path / "assets")
    page = report.write_comparison_page(tmp_path / "cmp.html", report.ComparisonPage("t", ["A", "B", "C"], rows))
    assert (tmp_path / "assets" / "viewer.js").is_file()
    text = page.read_text()
    assert EVIL not in text and "&lt;/script&gt;&lt;b&gt;x" in text
    srcs = re.findall(r'data-motion-src="([^"]+)" data-motion-key="([0-9a-f]{16})"', text)
    assert len(srcs) == 3  # the clip without joints has no 3D button
    assert text.count('<script src="assets/viewer.js"></script>') == 1
    files = sorted((tmp_path / "cmp.motion").iterdir())
    assert [f.name for f in files] == sorted(f"{k}.js" for _, k in srcs)
    for src, key in srcs:
        assert src == f"cmp.motion/{key}.js"
        body = (tmp_path / src).read_text()
        assert "<" not in body and "script" not in body.lower() and "child" not in body  # numbers only
        k, d = load_motion_file(tmp_path / src)
        assert k == key and d["frames"] == 45 and d["joints"] == 22 and d["parents"] == list(synthetic.PARENTS)
        assert d["sides"].count("L") == d["sides"].count("R") > 0
    _, d0 = load_motion_file(tmp_path / srcs[0][0])
    p = np.asarray(d0["positions"], np.float64).reshape(45, 22, 3) * d0["unit"]
    np.testing.assert_allclose(p, walk["positions"], atol=0.05 + 1e-9)  # rounded to 0.1 cm, world frame
    _, df = load_motion_file(tmp_path / srcs[2][0])
    pf = np.asarray(df["positions"]).reshape(45, 22, 3) * df["unit"]
    assert pf[..., 1].min() == pytest.approx(walk["positions"][..., 1].min() + 24.0, abs=0.06)  # not moved
    data = json.loads(re.search(r'id="flowreel-data">(.*?)</script>', text, re.S).group(1))
    v0, v1 = data["rows"][0]["view"], data["rows"][1]["view"]
    assert v0["y_lo"] == 0.0 and v0["y_hi"] == pytest.approx(walk["positions"][..., 1].max(), abs=0.1)  # the adult
    assert v1["y_lo"] == 0.0 and v1["y_hi"] == pytest.approx(walk["positions"][..., 1].max() + 24.0, abs=0.1)

    # Rewriting the page without a clip drops its data file; identical motions share one file.
    rows[0].clips[1] = report.Clip(label="copy", motion3d=motion3d(walk))
    report.write_comparison_page(tmp_path / "cmp.html", report.ComparisonPage("t", ["A", "B", "C"], rows))
    assert len(list((tmp_path / "cmp.motion").iterdir())) == 2
    rows[0].clips = [None, None, None]
    rows[1].clips = [None, None, None]
    text = report.write_comparison_page(tmp_path / "cmp.html",
                                        report.ComparisonPage("t", ["A", "B", "C"], rows)).read_text()
    assert not (tmp_path / "cmp.motion").exists() and "viewer.js" not in text and "view3d" not in text


def test_bad_joint_data_is_refused(tmp_path):
    walk = synthetic.walk(10)
    bad = [report.Motion3D(walk["positions"][..., :2], walk["parents"], 30.0),
           report.Motion3D(walk["positions"], list(walk["parents"])[:-1], 30.0),
           report.Motion3D(walk["positions"], [0] + list(walk["parents"])[1:], 30.0),  # the root its own parent
           report.Motion3D(walk["positions"] * np.nan, walk["parents"], 30.0),
           report.Motion3D(walk["positions"], walk["parents"], 0.0),
           report.Motion3D(walk["positions"], walk["parents"], 30.0, joint_names=["a"])]
    for m in bad:
        with pytest.raises(report.RenderInputError):
            report.motion_script(m)
    # On a page, such a clip loses its viewer (with a note), not the page or the other viewers.
    clips = [report.Clip(label="nan", video="a.mp4", motion3d=bad[3]), report.Clip(label="ok", motion3d=motion3d(walk))]
    text = report.write_comparison_page(tmp_path / "p.html", report.ComparisonPage("t", ["A", "B"], [
        report.Row("r", clips)])).read_text()
    assert text.count('class="view3d"') == 1 and "no 3D view: motion3d: positions contain NaN" in text
    assert len(list((tmp_path / "p.motion").iterdir())) == 1


def test_renderer_does_not_import_flowcore():
    for f in (REPO / "renderer").glob("*.py"):
        assert not re.search(r"^\s*(from|import)\s+flowcore\b", f.read_text(), re.M), f


# ------------------------------------------------------------------------------------------------
# the runner hands every clip's joints to the page
# ------------------------------------------------------------------------------------------------

@pytest.mark.data
@pytest.mark.gl
def test_runner_pages_carry_each_clips_joints(tmp_path, data_root):
    from renderer.backend import available_platforms

    if not available_platforms():
        pytest.skip("no off-screen OpenGL (EGL/OSMesa) for the runner's renders")
    from flowcore.batch.jobs import load_job
    from flowcore.batch.runner import Runner, default_executor

    big = "${data_root}/mixamo/Vampire_m/Catwalk Walk.bvh.gz"
    small = "${data_root}/mixamo/Kaya/Catwalk Walk.bvh.gz"
    (tmp_path / "v.yaml").write_text(f"""
name: viewer
defaults:
  render: {{width: 96, height: 96, filmstrip: 0, shadows: false}}
tasks:
  - {{id: big, kind: import, source: "{big}", prompt: "{EVIL}", seconds: 0.5}}
  - {{id: small, kind: import, source: "{small}", prompt: a person walks, seconds: 0.5}}
comparisons:
  - id: sizes
    columns: [big, small]
    rows:
      - [big, small]
""")
    job = load_job(tmp_path / "v.yaml", data_root=data_root)
    res = Runner(job, tmp_path / "out", default_executor(), progress=False).run()
    page = res.out_dir / "compare" / "sizes.html"
    text = page.read_text()
    assert EVIL not in text
    assert (res.out_dir / "assets" / "viewer.js").is_file() and '<script src="../assets/viewer.js">' in text
    srcs = re.findall(r'data-motion-src="([^"]+)"', text)
    assert srcs and len(srcs) == 2 and all(s.startswith("sizes.motion/") for s in srcs)
    heights = []
    for tid, src in zip(("big", "small"), srcs):
        _, d = load_motion_file(page.parent / src)
        with np.load(res.out_dir / "tasks" / tid / "motion.npz") as z:
            pos, parents, fps = z["positions"], z["parents"], float(z["fps"])
        assert d["fps"] == fps and d["parents"] == [int(x) for x in parents]
        np.testing.assert_allclose(np.asarray(d["positions"]).reshape(pos.shape) * d["unit"], pos, atol=0.051)
        heights.append(d["height"])
    assert heights[1] < 0.85 * heights[0]  # Kaya is smaller than the vampire: the page gets both as they are


# ------------------------------------------------------------------------------------------------
# the viewer in chromium
# ------------------------------------------------------------------------------------------------

def _clips_for_browser() -> tuple[list[dict], str]:
    """Two clips of one walk on characters of different size: real Mixamo data (Vampire_m and Kaya,
    60 fps) when ../shared/data is there, else the synthetic walk and a 0.6-scaled copy (30 fps)."""
    if (DATA_ROOT / "mixamo" / "Kaya").is_dir() and (DATA_ROOT / "mixamo" / "Vampire_m").is_dir():
        from flowcore.motion.loading import load_motion

        out = []
        for ch in ("Vampire_m", "Kaya"):
            m = load_motion(DATA_ROOT / "mixamo" / ch / "Catwalk Walk.bvh.gz", topology="flowreel22")
            n = int(round(4.0 * m.fps))
            out.append({"positions": m.positions()[:n], "parents": list(m.skeleton.parents), "fps": float(m.fps),
                        "joint_names": list(m.skeleton.joint_names), "label": ch})
        return out, "mixamo"
    a = synthetic.walk(120)
    b = dict(a, positions=a["positions"] * 0.6)
    return [dict(a, label="adult"), dict(b, label="child")], "synthetic"


def _figure_box(img: np.ndarray) -> tuple[int, int, int] | None:
    """(pixel count, top row, bottom row) of the saturated (figure-coloured) pixels, or None."""
    a = img.astype(int)
    sat = a.max(axis=2) - a.min(axis=2) > 45
    if sat.sum() < 30:
        return None
    rows = np.flatnonzero(sat.any(axis=1))
    return int(sat.sum()), int(rows[0]), int(rows[-1])


class _Session:
    def __init__(self, browser: Chromium, path: Path):
        self.requests: list[str] = []
        page = browser.open("about:blank")
        page.send("Emulation.setDeviceMetricsOverride", {"width": 1366, "height": 900, "deviceScaleFactor": 1,
                                                          "mobile": False})
        page.send("Network.enable")

        def on_event(msg):
            if msg.get("method") == "Network.requestWillBeSent":
                self.requests.append(msg["params"]["request"]["url"])

        browser._listeners.append((page.session, on_event))
        page.navigate(path.resolve().as_uri())
        self.page = page

    def canvas(self, k: int) -> np.ndarray:
        """Screenshot of the k-th open viewer's canvas (what chromium composited on screen)."""
        r = self.page.evaluate(f"""(() => {{ const c = document.querySelectorAll('.viewer3d canvas')[{k}];
            const b = c.getBoundingClientRect(); return {{x: b.left, y: b.top, w: b.width, h: b.height}}; }})()""")
        res = self.page.send("Page.captureScreenshot", {"format": "png", "clip": {
            "x": r["x"], "y": r["y"], "width": r["w"], "height": r["h"], "scale": 1}})
        return np.asarray(Image.open(io.BytesIO(base64.b64decode(res["data"]))).convert("RGB"))

    def state(self) -> list[dict]:
        return self.page.evaluate("window.flowreelViewers.state()")

    def until(self, expr: str, timeout: float = 20.0):
        return self.page.wait_for(expr, timeout_s=timeout)

    def scrub(self, frame: int) -> None:
        self.page.evaluate(f"""(() => {{ const s = document.querySelector('#row-0 .scrub'); s.value = '{frame}';
            s.dispatchEvent(new Event('input', {{bubbles: true}})); }})()""")
        self.until(f"window.flowreelViewers.state().every(s => s.videoFrame === {frame})")
        self.settle()

    def settle(self) -> None:
        """Two more animation frames: the canvas on screen is the one drawn last."""
        self.page.evaluate("new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")
        time.sleep(0.1)


def _errors(page) -> list[str]:
    """Page errors, less the software-GL driver's performance notes (not the page's doing)."""
    return [e for e in page.errors if not ("GL Driver Message" in e and "Performance" in e)]


@pytest.mark.browser
@needs_chromium
def test_viewer_draws_follows_the_row_and_keeps_one_scale(tmp_path):
    clips, source = _clips_for_browser()
    n_video = int(round(len(clips[0]["positions"]) / clips[0]["fps"] * VFPS))
    report.copy_assets(tmp_path / "assets")
    (tmp_path / "media").mkdir()
    cells = []
    for i, c in enumerate(clips):
        write_h264(tmp_path / "media" / f"{i}.mp4", n_video, (60 + 40 * i, 60, 60), size=(128, 128), fps=VFPS)
        cells.append(report.Clip(label=c["label"], video=f"media/{i}.mp4", fps=VFPS, frames=n_video,
                                 prompt=EVIL if i == 0 else "a person walks", motion3d=motion3d(c)))
    rows = [report.Row("walk", cells), report.Row("alone", [cells[0], None])]
    path = report.write_comparison_page(tmp_path / "compare.html",
                                        report.ComparisonPage("sizes", ["big", "small"], rows))
    mfps = clips[0]["fps"]

    with Chromium(extra_flags=("--enable-unsafe-swiftshader",)) as browser:
        s = _Session(browser, path)
        page = s.page
        s.until("Array.from(document.querySelectorAll('#row-0 video')).every(v => v.readyState >= 2)")
        assert page.evaluate("document.querySelectorAll('.cell b').length") == 0  # the prompt stays text
        assert EVIL in page.evaluate("document.querySelector('#row-0 .prompt').textContent")
        assert page.evaluate("document.querySelectorAll('#row-0 button.view3d').length") == 2
        assert page.evaluate("document.querySelectorAll('.viewer3d').length") == 0  # closed until asked
        page.evaluate("document.querySelectorAll('#row-0 button.view3d').forEach(b => b.click())")
        s.until("window.flowreelViewers.state().length === 2 && window.flowreelViewers.state().every(s => s.ready)")
        # the buttons and hint over the canvas would count as figure pixels: out of the pictures
        page.evaluate("document.querySelectorAll('.view3d, .vstyle, .vmsg').forEach(e => e.style.visibility = 'hidden')")

        # It draws: the floor grid and a coloured figure over the background colour.
        s.scrub(10)
        a10, b10 = s.canvas(0), s.canvas(1)
        if os.environ.get("FLOWREEL_VIEWER_SHOTS"):  # to look at them
            page.screenshot(Path(os.environ["FLOWREEL_VIEWER_SHOTS"]) / f"viewer-{source}.png", 1366, 900)
        for img in (a10, b10):
            assert img.shape[0] > 100 and img.shape[1] > 100
            off_bg = (np.abs(img.astype(int) - BG).max(axis=2) > 10).mean()
            assert off_bg > 0.2, off_bg  # the floor plane covers the lower part
            box = _figure_box(img)
            assert box is not None and box[0] > 300, box  # the figure
        st = s.state()
        assert all(v["videoFrame"] == 10 for v in st), st
        assert all(abs(v["motionFrame"] - 10 * mfps / VFPS) < 1e-3 for v in st), st  # motion time = video time

        # One scale per row: the smaller character is smaller on screen, by its height ratio.
        ha, hb = _figure_box(a10)[2] - _figure_box(a10)[1], _figure_box(b10)[2] - _figure_box(b10)[1]
        ratio = report.motion_script(cells[1].motion3d)[2]["y_hi"] / report.motion_script(cells[0].motion3d)[2]["y_hi"]
        assert abs(hb / ha - ratio) < 0.12, (source, ha, hb, ratio)

        # The frame follows the scrubber (and the picture changes with it) ...
        s.scrub(40)
        a40 = s.canvas(0)
        changed = (np.abs(a40.astype(int) - a10.astype(int)).max(axis=2) > 30).mean()
        assert changed > 0.003, changed
        s.scrub(10)
        again = s.canvas(0)
        same = (np.abs(again.astype(int) - a10.astype(int)).max(axis=2) > 30).mean()
        assert same < 0.3 * changed, (same, changed)  # the same frame again: the same picture

        # ... and the playing videos: after play/pause the viewer shows the video's current frame.
        page.evaluate("document.querySelector('#row-0 [data-act=\"play\"]').click()")
        time.sleep(1.0)
        playing = [v["videoFrame"] for v in s.state()]
        page.evaluate("document.querySelector('#row-0 [data-act=\"play\"]').click()")
        s.until("Array.from(document.querySelectorAll('#row-0 video')).every(v => v.paused && !v.seeking)")
        time.sleep(0.3)
        vframes = page.evaluate(f"""Array.from(document.querySelectorAll('#row-0 video')).map(v =>
            Math.floor(v.currentTime * {VFPS} + 1e-4))""")
        s.until(f"window.flowreelViewers.state().map(s => s.videoFrame).join() === '{','.join(map(str, vframes))}'")
        assert vframes[0] > 10 and min(playing) > 10, (playing, vframes)

        # Orbit (drag) and zoom (wheel) with real input events; both viewers of the row follow.
        s.scrub(10)
        before = s.canvas(0)
        r = page.evaluate("""(() => { const b = document.querySelector('.viewer3d canvas').getBoundingClientRect();
            return {x: b.left + b.width / 2, y: b.top + b.height / 2}; })()""")
        x, y = r["x"], r["y"]
        page.send("Input.dispatchMouseEvent", {"type": "mousePressed", "x": x, "y": y, "button": "left",
                                               "buttons": 1, "clickCount": 1})
        for k in range(1, 6):
            page.send("Input.dispatchMouseEvent", {"type": "mouseMoved", "x": x + 20 * k, "y": y + 8 * k,
                                                   "button": "left", "buttons": 1})
        page.send("Input.dispatchMouseEvent", {"type": "mouseReleased", "x": x + 100, "y": y + 40,
                                               "button": "left", "buttons": 0, "clickCount": 1})
        page.send("Input.dispatchMouseEvent", {"type": "mouseWheel", "x": x, "y": y, "deltaX": 0, "deltaY": 200})
        s.until("window.flowreelViewers.state().every(s => s.zoom > 1)")
        s.settle()
        st = s.state()
        assert all(v["az"] == pytest.approx(30 - 0.4 * 100) and v["el"] == pytest.approx(15 + 0.3 * 40)
                   and v["zoom"] > 1.2 for v in st), st
        turned = s.canvas(0)
        assert (np.abs(turned.astype(int) - before.astype(int)).max(axis=2) > 30).mean() > 0.01
        assert _figure_box(turned) is not None

        # Closing gives the video back; the other row is untouched.
        page.evaluate("document.querySelectorAll('#row-0 button.view3d')[1].click()")
        assert page.evaluate("document.querySelectorAll('.viewer3d').length") == 1
        pressed = page.evaluate("document.querySelectorAll('#row-0 button.view3d')[1].getAttribute('aria-pressed')")
        assert pressed == "false"

        assert page.evaluate("document.querySelectorAll('.status span').length") == 0
        time.sleep(0.2)
        assert _errors(page) == [], page.errors
        assert s.requests and all(u.startswith("file://") for u in s.requests), s.requests
        assert any("/compare.motion/" in u for u in s.requests)  # the data came from the files beside the page


@pytest.mark.browser
@needs_chromium
def test_viewer_reports_a_missing_data_file_without_script_errors(tmp_path):
    walk = synthetic.walk(30)
    report.copy_assets(tmp_path / "assets")
    write_h264(tmp_path / "a.mp4", 30, (90, 60, 60), size=(128, 128), fps=VFPS)
    rows = [report.Row("r", [report.Clip(label="a", video="a.mp4", fps=VFPS, frames=30, motion3d=motion3d(walk))])]
    path = report.write_comparison_page(tmp_path / "c.html", report.ComparisonPage("t", ["A"], rows))
    for f in (tmp_path / "c.motion").iterdir():
        f.unlink()
    with Chromium(extra_flags=("--enable-unsafe-swiftshader",)) as browser:
        page = browser.open(path)
        page.evaluate("document.querySelector('button.view3d').click()")
        msg = page.wait_for("document.querySelector('#row-0 .status').textContent")
        assert "could not load" in msg and "c.motion/" in msg
        assert "could not load" in page.evaluate("document.querySelector('.viewer3d .vmsg').textContent")
        assert not any(e.startswith(("exception", "console")) for e in page.errors), page.errors
