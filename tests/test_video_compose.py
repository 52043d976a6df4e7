"""The supplementary-video composer on its own (renderer.video_compose*, no job): real H.264 clips
in, one MP4 out through the real ffmpeg of imageio-ffmpeg; chapters and tags read back by ffmpeg,
frames decoded back and checked, title cards read by tesseract, the size budget, anonymous mode's
scrubbed container, and the section cache (one caption changed: one section encoded)."""

from __future__ import annotations

import getpass
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from video_helpers import write_h264  # noqa: E402

from renderer.encode import probe_video, read_video_frames  # noqa: E402
from renderer.video_compose import Cell, Section, grid_layout, safe_area  # noqa: E402
from renderer.video_compose_build import (ClipRef, SectionJob, VideoJob, build_video, file_sha256,  # noqa: E402
                                          ladder_kbps)
from renderer.video_compose_encode import ffmetadata, read_ffmetadata, stored_tags, webvtt  # noqa: E402

W, H, FPS = 480, 270, 30.0
COLORS = [(200, 40, 40), (40, 170, 60), (40, 60, 200)]
TITLE = "Unified conditional flow"


def clips(d: Path) -> list[ClipRef]:
    out = []
    for i, c in enumerate(COLORS):
        p = write_h264(d / f"clip{i}.mp4", 30, c, (96, 96))
        out.append(ClipRef(str(p), file_sha256(p), 30, 30.0))
    return out


def video_job(refs: list[ClipRef], caption: str = "Ours vs. baselines", anonymous: bool = False,
              max_mb: float = 5.0, vid: str = "supp") -> VideoJob:
    sec = lambda kind, n, **kw: Section(kind=kind, width=W, height=H, fps=FPS, n_frames=n, **kw)  # noqa: E731
    grid = sec("grid", 60, heading="Overview", caption=caption, cols=3,
               cells=[Cell("ours", (0.0, 0.45, 0.7)), Cell("copy", (0.9, 0.6, 0.0)), Cell("ik", None)])
    return VideoJob(id=vid, width=W, height=H, fps=FPS, max_mb=max_mb, anonymous=anonymous, title="A secret title",
                    sections=[SectionJob(sec("title", 45, text=TITLE, subtitle="Supplementary video"), [], TITLE),
                              SectionJob(sec("text", 30, text="Comparisons"), [], "Comparisons"),
                              SectionJob(grid, refs, "Overview", caption),
                              SectionJob(sec("grid", 30, heading="Walk", cells=[Cell("walk", None)]), refs[:1], "Walk")])


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    d = tmp_path_factory.mktemp("vc")
    refs = clips(d)
    rec = build_video(video_job(refs), d / "videos", d / "videos" / "sections", "test")
    return d, refs, rec


def starts(job: VideoJob) -> list[float]:
    out, t = [], 0.0
    for s in job.sections:
        out.append(t)
        t += s.section.n_frames / FPS
    return out


def test_file_chapters_and_duration(built):
    d, refs, rec = built
    mp4 = d / "videos" / "supp.mp4"
    info = probe_video(mp4)
    job = video_job(refs)
    n = sum(s.section.n_frames for s in job.sections)
    assert info["ok"] and info["codec"] == "h264" and info["pix_fmt"] == "yuv420p"
    assert (info["width"], info["height"]) == (W, H)
    assert info["frames"] == n == rec["frames"]
    assert abs(info["duration"] - n / FPS) <= len(job.sections) / FPS
    assert info["boxes"].index("moov") < info["boxes"].index("mdat")  # +faststart
    tags, chapters = read_ffmetadata(mp4)
    assert [c["title"] for c in chapters] == [TITLE, "Comparisons", "Overview", "Walk"]
    for c, t0, s in zip(chapters, starts(job), job.sections):
        assert abs(c["start"] - t0) <= 1 / FPS
        assert abs(c["end"] - c["start"] - s.section.n_frames / FPS) <= 1 / FPS
    assert tags.get("title") == "A secret title"  # not anonymous: the title is kept
    assert rec["bytes"] == mp4.stat().st_size <= 5.0 * 1e6 and rec["within_budget"]


def test_decoded_grid_frame_shows_each_clip_in_its_cell(built):
    d, refs, _ = built
    frames = list(read_video_frames(d / "videos" / "supp.mp4"))
    job = video_job(refs)
    k = int(round(starts(job)[2] * FPS)) + 30  # inside the 3-cell grid section
    lay = grid_layout(W, H, 1, 3, 1.0, True, True, False)
    for box, color in zip(lay.cells, COLORS):
        cell = frames[k][box.y + 4:box.y + box.h - 4, box.x + 4:box.x + box.w - 4].reshape(-1, 3)
        med = np.median(cell, axis=0)
        # yuv420p round trip of a flat colour at CRF 20: a few levels; the moving white bar is 1 column
        assert np.all(np.abs(med - np.array(color)) <= 12), (med, color)
    # the title card is the background with dark text: mostly light, some dark pixels
    title = frames[20].astype(int)
    assert (title.mean(axis=2) < 80).mean() > 0.002 and np.median(title) > 200


def ocr(img: np.ndarray) -> str:
    """tesseract on a 3x upscaled grey image (the cards' text is 15-25 px high at 270p)."""
    from PIL import Image

    exe = shutil.which("tesseract")
    g = Image.fromarray(img).convert("L")
    g = g.resize((g.width * 3, g.height * 3), Image.LANCZOS)
    proc = subprocess.run([exe, "stdin", "stdout", "--psm", "6"], input=_png(g), capture_output=True)
    return proc.stdout.decode("utf-8", "replace")


def _png(img) -> bytes:
    import io

    b = io.BytesIO()
    img.save(b, format="PNG")
    return b.getvalue()


@pytest.mark.skipif(shutil.which("tesseract") is None, reason="tesseract not installed (apt-get install tesseract-ocr)")
def test_ocr_reads_title_and_caption(built):
    d, refs, _ = built
    frames = list(read_video_frames(d / "videos" / "supp.mp4"))
    text = ocr(frames[20]).lower()
    for word in ("unified", "conditional", "flow", "supplementary"):
        assert word in text, text
    k = int(round(starts(video_job(refs))[2] * FPS)) + 30
    assert "baselines" in ocr(frames[k]).lower()


def test_side_files(built):
    d, _, rec = built
    v = d / "videos"
    vtt = (v / "supp.vtt").read_text()
    assert vtt.startswith("WEBVTT") and "00:00:02.500 --> 00:00:04.500" in vtt and "Ours vs. baselines" in vtt
    assert (v / "supp.chapters.vtt").read_text().count("-->") == 4
    from PIL import Image

    with Image.open(v / "supp.poster.png") as im:
        assert im.size == (W, H)
    with Image.open(v / "supp.contact.png") as im:
        assert im.width > 320 and im.height > 100


_SEEK_PAGE = """<!doctype html>
<html><head><meta charset="utf-8"></head><body>
<video id="v" src="{src}" muted preload="auto"></video><canvas id="c" width="{w}" height="{h}"></canvas>
<pre id="result">pending</pre>
<script>
const v = document.getElementById("v"), out = {{}}, seeks = {seeks};
let i = 0;
function report() {{ document.getElementById("result").textContent = "FLOW" + "REEL_RESULT:" + JSON.stringify(out); }}
function next() {{
  if (i >= seeks.length) {{ report(); return; }}
  v.currentTime = seeks[i];
}}
v.addEventListener("seeked", () => {{
  const ctx = document.getElementById("c").getContext("2d");
  ctx.drawImage(v, 0, 0, {w}, {h});
  const d = ctx.getImageData(0, 0, {w}, {h}).data, cols = {colors}, counts = cols.map(() => 0);
  for (let p = 0; p < d.length; p += 4)
    cols.forEach((c, k) => {{ if (Math.abs(d[p] - c[0]) < 25 && Math.abs(d[p + 1] - c[1]) < 25 &&
                                  Math.abs(d[p + 2] - c[2]) < 25) counts[k]++; }});
  out["t" + i] = {{time: v.currentTime, readyState: v.readyState, counts}};
  i++; next();
}});
v.addEventListener("canplaythrough", () => {{ out.readyState = v.readyState; out.duration = v.duration; next(); }},
                   {{once: true}});
v.addEventListener("error", () => {{ out.error = v.error ? v.error.code : -1; report(); }});
</script></body></html>
"""


def test_plays_in_chromium_and_seeks_to_a_chapter(built, tmp_path):
    """Headless Chromium: the MP4 reaches readyState 4 (HAVE_ENOUGH_DATA); seeking to the start of
    the grid chapter (plus two frames, as a player's chapter list lands on the keyframe) shows the
    three clips' colours in the drawn frame, and seeking into the text card before it shows none."""
    import json

    from devkit.browser import dump_dom, extract_result, find_chromium

    if find_chromium() is None:
        pytest.skip("chromium not installed")
    d, refs, _ = built
    mp4 = (d / "videos" / "supp.mp4").resolve()
    _, chapters = read_ffmetadata(mp4)
    grid_start = next(c["start"] for c in chapters if c["title"] == "Overview")
    text_start = next(c["start"] for c in chapters if c["title"] == "Comparisons")
    page = tmp_path / "seek.html"
    page.write_text(_SEEK_PAGE.format(src=mp4.as_uri(), w=W, h=H, colors=json.dumps([list(c) for c in COLORS]),
                                      seeks=json.dumps([grid_start + 2 / FPS, text_start + 2 / FPS])))
    res = None
    for _ in range(3):   # on a loaded machine chromium may dump the page before its media events ran
        res = extract_result(dump_dom(page, virtual_time_budget_ms=30000, timeout_s=240,
                                      extra_args=("--allow-file-access-from-files",)))
        if res is not None:
            break
    assert res is not None and "error" not in res, res
    assert res["readyState"] == 4 and abs(res["duration"] - rec_duration(refs)) <= 2 / FPS
    grid, text = res["t0"], res["t1"]
    assert abs(grid["time"] - (grid_start + 2 / FPS)) < 1e-3 and grid["readyState"] >= 2
    cell_px = 0.5 * (W / 4) * (H / 4)        # each cell covers far more than this many pixels at 480x270
    assert all(c > cell_px for c in grid["counts"]), grid
    assert all(c < 0.01 * cell_px for c in text["counts"]), text


def rec_duration(refs) -> float:
    return sum(s.section.n_frames for s in video_job(refs).sections) / FPS


def test_one_caption_changed_encodes_one_section(tmp_path):
    refs = clips(tmp_path)
    out, secs = tmp_path / "videos", tmp_path / "videos" / "sections"
    r1 = build_video(video_job(refs), out, secs, "test")
    assert r1["encoded"] == 4 and r1["joined"]
    before = {p.name: (p.stat().st_mtime_ns, file_sha256(p)) for p in secs.glob("*.mp4")}
    r2 = build_video(video_job(refs, caption="A new caption"), out, secs, "test", r1)
    assert r2["encoded"] == 1 and r2["encoded_sections"] == [2] and r2["reused"] == 3 and r2["joined"]
    after = {p.name: (p.stat().st_mtime_ns, file_sha256(p)) for p in secs.glob("*.mp4")}
    assert len(set(after) - set(before)) == 1
    assert all(after[k] == v for k, v in before.items())  # the other sections' files untouched
    assert [s["key"] for i, s in enumerate(r2["sections"]) if i != 2] == \
        [s["key"] for i, s in enumerate(r1["sections"]) if i != 2]
    mtime = (out / "supp.mp4").stat().st_mtime_ns
    r3 = build_video(video_job(refs, caption="A new caption"), out, secs, "test", r2)
    assert r3["encoded"] == 0 and not r3["joined"] and (out / "supp.mp4").stat().st_mtime_ns == mtime
    assert "A new caption" in (out / "supp.vtt").read_text()


def test_size_budget_met_with_two_passes(tmp_path):
    """Noise clips do not compress: one capped pass misses a tight budget, two passes meet it."""
    rng = np.random.default_rng(0)
    import imageio_ffmpeg

    p = tmp_path / "noise.mp4"
    w = imageio_ffmpeg.write_frames(str(p), (96, 96), fps=30, codec="libx264", pix_fmt_out="yuv420p",
                                    output_params=["-crf", "10"])
    w.send(None)
    for _ in range(30):
        w.send(rng.integers(0, 256, (96, 96, 3), dtype=np.uint8))
    w.close()
    ref = ClipRef(str(p), file_sha256(p), 30, 30.0)
    sec = Section(kind="grid", width=W, height=H, fps=FPS, n_frames=90, cols=3, aspect=1.0,
                  cells=[Cell("a"), Cell("b"), Cell("c")])
    job = VideoJob("tight", W, H, FPS, 0.06, False, None, [SectionJob(sec, [ref] * 3, "noise")])
    rec = build_video(job, tmp_path / "v", tmp_path / "v" / "s", "test")
    assert rec["rate"]["mode"] == "two-pass"
    assert rec["bytes"] <= 0.06 * 1e6 and rec["within_budget"]
    assert probe_video(tmp_path / "v" / "tight.mp4")["frames"] == 90


def test_anonymous_container_is_scrubbed(tmp_path):
    refs = clips(tmp_path)
    rec = build_video(video_job(refs, anonymous=True, vid="anon"), tmp_path / "v", tmp_path / "v" / "s", "test")
    mp4 = tmp_path / "v" / "anon.mp4"
    tags = stored_tags(mp4)
    fmt = tags.get("format", {})
    assert not {"title", "comment", "encoder", "artist", "author"} & set(fmt), fmt
    for k, v in tags.items():
        if k.startswith("stream"):
            assert "encoder" not in v, v
    data = mp4.read_bytes()
    for bad in (getpass.getuser(), socket.gethostname(), str(tmp_path), "Lavf", "Lavc", "A secret title"):
        if len(bad) >= 3:
            assert bad.encode() not in data, bad
    assert b"x264" in data  # the codec's own SEI stays (allowed: it names no person, machine or path)
    assert rec["anonymous"] and read_ffmetadata(mp4)[1][0]["title"] == TITLE


def test_layout_stays_in_safe_area_with_even_cells():
    for (w, h), (r, c) in [((1920, 1080), (2, 3)), ((1280, 720), (1, 8)), ((320, 180), (3, 1))]:
        safe = safe_area(w, h)
        lay = grid_layout(w, h, r, c, 4 / 3, True, True, r > 1)
        assert lay.cell_w % 2 == 0 and lay.cell_h % 2 == 0
        for b in lay.cells + lay.labels + [lay.heading, lay.caption]:
            assert safe.x <= b.x and b.x + b.w <= safe.x + safe.w and safe.y <= b.y and b.y + b.h <= safe.y + safe.h


def test_strips_wrap_into_the_rows_that_give_the_largest_cells():
    """A gallery or sweep of n cells is laid out rows x cols (best_wrap), not as one row: nine 4:3
    cells in a 1920x1080 frame get cells over 1.5x wider on two rows than on one, with one row left
    short, and every cell of the chosen layout still fits the safe area."""
    from renderer.video_compose import best_wrap

    rows, cols = best_wrap(9, 1920, 1080, 4 / 3, True, True)
    assert rows > 1 and (rows - 1) * cols < 9 <= rows * cols
    wrapped = grid_layout(1920, 1080, rows, cols, 4 / 3, True, True, False)
    strip = grid_layout(1920, 1080, 1, 9, 4 / 3, True, True, False)
    assert wrapped.cell_w > 1.5 * strip.cell_w
    for r2 in range(1, 10):   # no other wrap of nine cells gives larger ones
        c2 = -(-9 // r2)
        assert grid_layout(1920, 1080, r2, c2, 4 / 3, True, True, False).cell_w <= wrapped.cell_w
    assert best_wrap(2, 1920, 1080, 4 / 3, True, True) == (1, 2)     # two cells stay side by side


def test_long_row_labels_are_set_smaller_to_fit():
    """A row label that is one long word (a task id) is set smaller until it fits its box."""
    from renderer.text import get_font
    from renderer.video_compose import Box, Layer

    lay = Layer(400, 200)
    box, px = Box(0, 0, 120, 60), 24
    assert get_font(px).getlength("gen-walk-circle") > box.w
    lay.text_centered(box, "gen-walk-circle", px)
    ink = np.asarray(lay.img)[..., 3] > 0
    cols = np.nonzero(ink.any(axis=0))[0]
    assert len(cols) and cols.max() < box.x + box.w                  # nothing drawn past the box


def test_text_escaping_and_rate_ladder():
    vtt = webvtt([(0.0, 1.5, "a <b> & c\n\nnext")])
    assert "a &lt;b&gt; &amp; c\nnext" in vtt and "00:00:00.000 --> 00:00:01.500" in vtt
    meta = ffmetadata([("a=b;c#d", 0.0, 1.0)], title="t\nx")
    assert "title=a\\=b\\;c\\#d" in meta and "title=t\\\nx" in meta
    assert ladder_kbps(1000) <= 1000 and ladder_kbps(1000) > 1000 / 2 ** (1 / 16) - 1
    assert ladder_kbps(1000) == ladder_kbps(1003)  # small changes of length keep the rate (and the cache)
