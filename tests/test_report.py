"""Comparison/index pages: escaping, prompt diffs, plots, and the real page in headless chromium
(real H.264 videos, synchronised controls, no JavaScript errors)."""

from __future__ import annotations

import html
import json
import re
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from devkit.browser import find_chromium
from devkit.devtools import Chromium
from renderer import report

FPS = 30.0

from video_helpers import write_h264  # noqa: E402  (tests/video_helpers.py, real H.264 test media)


# ------------------------------------------------------------------------------------------------
# prompt diff, escaping, plots (no browser)
# ------------------------------------------------------------------------------------------------

def test_prompt_diff_marks_changed_words_and_rebuilds_both_texts():
    src = "a person walks forward slowly."
    tgt = "a person walks forward sadly, head down."
    segs = report.prompt_diff(src, tgt)
    assert "".join(t for op, t in segs if op != "del") == tgt
    assert "".join(t for op, t in segs if op != "ins") == src
    ins = "".join(t for op, t in segs if op == "ins")
    dels = "".join(t for op, t in segs if op == "del")
    assert "sadly" in ins and "head" in ins and "down" in ins
    assert "slowly" in dels
    assert "walks" not in ins + dels and "person" not in ins + dels


def _page(tmp: Path, clips_rows, columns, title="Edits") -> Path:
    report.copy_assets(tmp / "assets")
    rows = [report.Row(label=f"row {i}", clips=c) for i, c in enumerate(clips_rows)]
    page = report.ComparisonPage(title=title, columns=columns, rows=rows, job_title="job")
    return report.write_comparison_page(tmp / "compare.html", page)


EVIL = "<script>alert(1)</script>"
EVIL_ATTR = '"><img src=x onerror=alert(2)>'


def test_user_text_is_escaped_in_html_and_json(tmp_path):
    clip = report.Clip(label=EVIL_ATTR, prompt=EVIL, source_prompt="a person walks", video="v.mp4",
                       params={"note": EVIL}, metrics={EVIL: 1.0})
    path = _page(tmp_path, [[clip]], [EVIL], title=EVIL)
    text = path.read_text()
    assert "<script>alert" not in text
    assert "<img src=x" not in text
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in text
    # The JSON block for scripts cannot close its <script> element early.
    block = re.search(r'<script type="application/json" id="flowreel-data">(.*?)</script>', text, re.S).group(1)
    assert "<" not in block and json.loads(block)["rows"][0]["label"] == "row 0"
    # Only local assets; a CSP meta tag forbids remote loads.
    csp = re.search(r'http-equiv="Content-Security-Policy" content="([^"]*)"', text).group(1)
    assert html.unescape(csp) == report.CSP and "default-src 'none'" in report.CSP
    for f in [path, *Path(tmp_path / "assets").iterdir()]:
        assert not re.search(r"(?:https?:)?//[a-z0-9.-]+\.[a-z]{2,}", f.read_text(), re.I), f


def test_index_page_escapes_and_links(tmp_path):
    page = report.IndexPage(
        title=EVIL, comparisons=[report.IndexLink("cmp <b>", "compare/c.html")],
        tasks=[report.IndexTask(id="walk", kind="generate", prompt=EVIL, status="done",
                                links={"video": "tasks/walk/video.mp4"}, seconds=1.25)],
        info={"flowreel": "0.1.0", "seconds": 12.345})
    text = report.write_index_page(tmp_path / "index.html", page).read_text()
    assert "<script>alert" not in text and "&lt;script&gt;" in text
    assert 'href="compare/c.html"' in text and "cmp &lt;b&gt;" in text
    assert 'href="tasks/walk/video.mp4"' in text and "1.2 s" in text


def _colored_fraction(png: Path) -> float:
    """Share of strongly coloured (blue or red) pixels: the contact bars."""
    a = np.asarray(Image.open(png).convert("RGB")).astype(int)
    r, g, b = a[..., 0], a[..., 1], a[..., 2]
    blue = (b - r > 60) & (b - g > 30)
    red = (r - b > 60) & (r - g > 60)
    return float((blue | red).mean())


def test_contact_timeline_draws_bars_only_where_feet_touch(tmp_path):
    t = 90
    none = np.zeros((t, 4), bool)
    half = np.zeros((t, 4), bool)
    half[: t // 2] = True
    allc = np.ones((t, 4), bool)
    f0 = _colored_fraction(report.plot_foot_contacts([("x", none, FPS)], tmp_path / "n.png"))
    f1 = _colored_fraction(report.plot_foot_contacts([("x", half, FPS)], tmp_path / "h.png"))
    f2 = _colored_fraction(report.plot_foot_contacts([("x", allc, FPS)], tmp_path / "a.png"))
    assert f0 < 0.002
    assert f2 > 0.1
    assert 0.35 < f1 / f2 < 0.65


def test_trajectory_and_speed_plots(tmp_path):
    t, j = 60, 5
    pos = np.zeros((t, j, 3))
    pos[:, :, 2] = np.linspace(0, 120, t)[:, None]  # walking 120 cm along +Z in 2 s
    pos[:, :, 1] = np.arange(j) * 20.0
    still = np.zeros_like(pos)
    s = report.joint_speeds(pos, FPS)
    assert s.shape == (t - 1, j)
    np.testing.assert_allclose(s, 120 / (t - 1) * FPS)
    assert not report.joint_speeds(still, FPS).any()
    p1 = report.plot_root_trajectory([("walk", pos), ("still", still)], tmp_path / "traj.png")
    p2 = report.plot_joint_speeds([("walk", pos, FPS), ("still", still, FPS)], tmp_path / "speed.png")
    for p in (p1, p2):
        im = Image.open(p)
        assert im.format == "PNG" and im.size[0] > 300
    with pytest.raises(report.RenderInputError):
        report.plot_root_trajectory([("bad", np.zeros((5, 3)))], tmp_path / "bad.png")
    plots = report.row_plots(tmp_path / "plots", tmp_path, "r0", [("walk", pos, None, FPS)])
    assert [p.title for p in plots] == ["Root trajectory", "Joint speed"]  # no contacts given
    assert plots[0].src == "plots/r0-trajectory.png"


# ------------------------------------------------------------------------------------------------
# the real page in chromium
# ------------------------------------------------------------------------------------------------

def _times(page, row=0):
    return page.evaluate(f"""Array.from(document.querySelectorAll('#row-{row} video')).map(v => (
        {{t: v.currentTime, paused: v.paused, rs: v.readyState, d: v.duration}}))""")


def _click(page, selector):
    page.evaluate(f"document.querySelector({json.dumps(selector)}).click()")


needs_chromium = pytest.mark.skipif(find_chromium() is None, reason="Debian chromium is not installed")


@pytest.mark.browser
@needs_chromium
def test_page_in_chromium_plays_videos_in_sync_without_errors(tmp_path):
    vdir = tmp_path / "media"
    vdir.mkdir()
    write_h264(vdir / "a.mp4", 90, (200, 40, 40))
    write_h264(vdir / "b.mp4", 90, (40, 200, 40))
    write_h264(vdir / "c.mp4", 60, (40, 40, 200))  # shorter: holds its last frame at the end
    row0 = [report.Clip(label="source", video="media/a.mp4", fps=FPS, frames=90, prompt="a person walks"),
            report.Clip(label="edit", video="media/b.mp4", fps=FPS, frames=90, prompt=EVIL,
                        source_prompt="a person walks", params={"tau_min": 0.1}, metrics={"skate": 1.5}),
            report.Clip(label="retarget", video="media/c.mp4", fps=FPS, frames=60)]
    row1 = [report.Clip(label="alone", video="media/a.mp4", fps=FPS, frames=90), None, None]
    path = _page(tmp_path, [row0, row1], ["Source", "Edit", "Retarget"])
    frame = 1.0 / FPS

    def spread(vs):
        t = [v["t"] for v in vs]
        return max(t) - min(t)

    with Chromium() as browser:
        page = browser.open(path)
        page.wait_for("Array.from(document.querySelectorAll('video')).every(v => v.readyState >= 2)")
        assert page.evaluate("(window.flowreelRows || []).length") == 2
        ready = _times(page)
        assert abs(ready[0]["d"] - 3.0) < 0.05 and abs(ready[2]["d"] - 2.0) < 0.05

        _click(page, "#row-0 [data-act='play']")
        time.sleep(1.0)
        play = _times(page)
        assert all(not v["paused"] for v in play)
        assert play[0]["t"] > 0.1, play  # advancing (no upper bound: the machine may be loaded)
        assert spread(play) <= frame, play
        assert _times(page, 1)[0]["t"] == 0.0 and _times(page, 1)[0]["paused"]  # other row untouched

        page.evaluate("(() => { const v = document.querySelectorAll('#row-0 video')[1]; v.currentTime += 0.4; })()")
        def until(pred, timeout=10.0):
            """Poll the row's video times until pred(times) holds (a loaded machine seeks slowly)."""
            deadline = time.monotonic() + timeout
            vs = _times(page)
            while not pred(vs) and time.monotonic() < deadline:
                time.sleep(0.05)
                vs = _times(page)
            return vs

        resynced = until(lambda vs: spread(vs) <= frame)  # the follower pushed 0.4 s ahead is pulled back
        assert spread(resynced) <= frame, resynced

        _click(page, "#row-0 [data-act='play']")  # pause
        paused = until(lambda vs: all(v["paused"] for v in vs) and spread(vs) <= frame)
        assert all(v["paused"] for v in paused) and spread(paused) <= frame, paused

        def at_frame(k):
            return lambda vs: all(abs(v["t"] - (k + 0.5) / FPS) < 0.5 * frame for v in vs)

        page.evaluate("""(() => { const s = document.querySelector('#row-0 .scrub'); s.value = '30';
                          s.dispatchEvent(new Event('input', {bubbles: true})); })()""")
        assert at_frame(30)(until(at_frame(30))), _times(page)
        assert page.evaluate("document.querySelector('#row-0 .time').textContent").startswith("frame 31 / 90")

        _click(page, "#row-0 [data-act='next']")
        assert at_frame(31)(until(at_frame(31))), _times(page)
        assert page.evaluate("document.querySelector('#row-0 .scrub').value") == "31"
        _click(page, "#row-0 [data-act='prev']")
        _click(page, "#row-0 [data-act='prev']")
        assert at_frame(29)(until(at_frame(29))), _times(page)

        page.evaluate("""(() => { const s = document.querySelector('#row-0 .speed'); s.value = '2';
                          s.dispatchEvent(new Event('change', {bubbles: true})); })()""")
        rates = page.evaluate("Array.from(document.querySelectorAll('#row-0 video')).map(v => v.playbackRate)")
        assert rates == [2, 2, 2], rates  # one speed control drives the whole row
        _click(page, "#row-0 [data-act='play']")
        fast = until(lambda vs: vs[0]["t"] > 2.0 + 3 * frame)  # a and b run on past c's end (2 s)
        _click(page, "#row-0 [data-act='play']")
        assert spread(fast[:2]) <= frame, fast
        assert abs(fast[2]["t"] - (2.0 - 0.5 * frame)) <= frame, fast  # the shorter clip c holds its last frame

        # Escaped user text is shown as text, never run.
        assert page.evaluate("document.querySelectorAll('#row-0 .prompt')[1].textContent").find(EVIL) >= 0
        assert page.evaluate("document.querySelectorAll('script').length") == 2  # data block + report.js
        assert page.evaluate("document.querySelectorAll('.status span').length") == 0
        time.sleep(0.2)
        assert page.errors == [], page.errors


@pytest.mark.browser
@needs_chromium
def test_page_reports_a_missing_video_without_script_errors(tmp_path):
    write_h264(tmp_path / "a.mp4", 30, (200, 40, 40))
    row = [report.Clip(label="ok", video="a.mp4", fps=FPS, frames=30),
           report.Clip(label="gone", video="missing.mp4", fps=FPS, frames=30)]
    path = _page(tmp_path, [row], ["A", "B"])
    with Chromium() as browser:
        page = browser.open(path)
        msg = page.wait_for("document.querySelector('#row-0 .status').textContent")
        assert "missing.mp4" in msg
        # the failed load is a browser log entry, but no script error is thrown
        assert page.errors and all(e.startswith("log ") for e in page.errors), page.errors


@pytest.mark.browser
@needs_chromium
def test_row_starts_at_its_poster_frame_and_counts_like_the_video(tmp_path):
    """A row with start = 45 (the job's poster_frame) opens on frame 45: the scrubber, the counter
    ("frame 46 / 90", numbered from 1 like the counter drawn in the videos) and every video's time;
    the first step goes on from there. Start 0 (poster_frame: first) opens on frame 0."""
    write_h264(tmp_path / "a.mp4", 90, (200, 40, 40))
    write_h264(tmp_path / "b.mp4", 60, (40, 200, 40))
    write_h264(tmp_path / "c.mp4", 30, (40, 40, 200))  # shorter than the start: holds its last frame
    report.copy_assets(tmp_path / "assets")
    rows = [report.Row(label="mid", start=45, clips=[report.Clip(label="a", video="a.mp4", fps=FPS, frames=90),
                                                     report.Clip(label="b", video="b.mp4", fps=FPS, frames=60),
                                                     report.Clip(label="c", video="c.mp4", fps=FPS, frames=30)]),
            report.Row(label="first", clips=[report.Clip(label="a", video="a.mp4", fps=FPS, frames=90)])]
    path = report.write_comparison_page(tmp_path / "compare.html",
                                        report.ComparisonPage(title="t", columns=["A", "B", "C"], rows=rows))
    text = path.read_text()
    assert 'value="45"' in text and "frame 46 / 90</span>" in text and "frame 1 / 90</span>" in text
    frame = 1.0 / FPS
    with Chromium() as browser:
        page = browser.open(path)
        page.wait_for("Array.from(document.querySelectorAll('video')).every(v => v.readyState >= 2 && !v.seeking)")
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and abs(_times(page)[0]["t"] - 45.5 / FPS) > 0.5 * frame:
            time.sleep(0.05)
        a, b, c = _times(page)
        assert abs(a["t"] - 45.5 / FPS) < 0.5 * frame, a
        assert abs(c["t"] - (1.0 - 0.5 * frame)) < frame, c
        assert abs(b["t"] - 45.5 / FPS) < 0.5 * frame, b  # the shorter clip (60 frames) is there too
        assert page.evaluate("document.querySelector('#row-0 .scrub').value") == "45"
        assert page.evaluate("document.querySelector('#row-0 .time').textContent").startswith("frame 46 / 90")
        assert _times(page, 1)[0]["t"] == 0.0
        assert page.evaluate("document.querySelector('#row-1 .time').textContent").startswith("frame 1 / 90")
        _click(page, "#row-0 [data-act='next']")
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and abs(_times(page)[0]["t"] - 46.5 / FPS) > 0.5 * frame:
            time.sleep(0.05)
        assert abs(_times(page)[0]["t"] - 46.5 / FPS) < 0.5 * frame
        assert page.evaluate("document.querySelector('#row-0 .scrub').value") == "46"
        assert page.errors == [], page.errors
