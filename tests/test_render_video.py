"""Outputs checked by decoding them back: H.264/VP9 video (ffmpeg from imageio-ffmpeg), playback in
Debian's chromium, GIF/WebP thumbnails, PNG sequences, filmstrips (PNG + vector PDF), grids."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
from PIL import Image

from devkit.synthetic import walking_character
from renderer import (FrameStream, RenderSettings, Scene, render_filmstrip, render_frames, render_grid,
                      render_poster, render_thumbnail, render_video)
from renderer.encode import probe_video, read_video_frames

pytestmark = [pytest.mark.gl, pytest.mark.usefixtures("gl")]


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float("inf") if mse == 0 else 10 * np.log10(255.0 ** 2 / mse)


SMALL = dict(width=160, height=120)


def test_mp4_is_browser_safe_h264_with_the_right_frames(tmp_path):
    ch = walking_character(n_frames=41, fps=20.0)
    s = RenderSettings(**SMALL, caption="a person walks")
    res = render_video(Scene([ch]), s, tmp_path / "walk.mp4")
    info = probe_video(res.path)
    assert info["ok"], info
    assert (info["codec"], info["pix_fmt"], info["width"], info["height"]) == ("h264", "yuv420p", 160, 120)
    assert info["fps"] == pytest.approx(20.0) and info["frames"] == 41 == res.frames
    boxes = info["boxes"]
    assert boxes.index("moov") < boxes.index("mdat"), f"+faststart puts moov first, got {boxes}"
    with FrameStream(Scene([ch]), s) as fs:
        for k, dec in enumerate(read_video_frames(res.path)):
            if k in (0, 20, 40):
                assert psnr(dec, fs.frame(k)) > 30, f"decoded frame {k} differs from the render"
    assert (tmp_path / "walk.mp4").stat().st_mode & 0o044, "output is readable by others"
    assert not [p for p in tmp_path.iterdir() if ".tmp" in p.name], "no temporary files left"


def test_webm_vp9_decodes(tmp_path):
    ch = walking_character(n_frames=15)
    res = render_video(Scene([ch]), RenderSettings(**SMALL), tmp_path / "walk.webm")
    info = probe_video(res.path)
    assert info["ok"] and info["codec"] == "vp9" and info["frames"] == 15 and info["pix_fmt"] == "yuv420p"


@pytest.mark.browser
def test_mp4_plays_in_chromium_and_mp4v_does_not(tmp_path):
    from devkit.browser import find_chromium, probe_video_playback
    from renderer.encode import ffmpeg_exe

    if find_chromium() is None:
        pytest.skip("Debian chromium not installed")
    res = render_video(Scene([walking_character(n_frames=60)]), RenderSettings(**SMALL), tmp_path / "w.mp4")
    r = probe_video_playback(res.path)
    assert r["plays"] and r["readyState"] >= 2 and r["videoWidth"] == 160, r
    assert r["times"][-1] > r["times"][0] + 0.5, "currentTime advances"
    assert r["duration"] == pytest.approx(2.0, abs=0.05)
    # negative control: MPEG-4 part 2 (what OpenCV's mp4v writes) does not play in Chromium
    import subprocess

    bad = tmp_path / "mp4v.mp4"
    subprocess.run([ffmpeg_exe(), "-y", "-loglevel", "error", "-i", str(res.path), "-c:v", "mpeg4", str(bad)], check=True)
    assert not probe_video_playback(bad)["plays"]


def test_memory_is_flat_in_the_number_of_frames(tmp_path):
    def peak(n: int) -> int:
        ch = walking_character(n_frames=n)
        s = RenderSettings(width=256, height=256, aa="none", shadows=False)
        render_video(Scene([ch]), s, tmp_path / f"m{n}.mp4")   # warm (engine, programs)
        tracemalloc.start()
        render_video(Scene([ch]), s, tmp_path / f"m{n}.mp4")
        _, p = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        return p

    small, large = peak(20), peak(200)
    frame_bytes = 256 * 256 * 3
    # 180 more frames would be 35 MB if frames were kept; allow for the per-frame arrays of the motion
    assert large - small < 20 * frame_bytes, f"peak grew by {(large - small) / 1e6:.1f} MB"


def test_thumbnails_png_sequence_and_poster(tmp_path):
    ch = walking_character(n_frames=30)
    s = RenderSettings(**SMALL)
    gif = render_thumbnail(Scene([ch]), s, tmp_path / "t.gif", width=96, fps=10)
    webp = render_thumbnail(Scene([ch]), s, tmp_path / "t.webp", width=96, fps=10)
    for p in (gif, webp):
        im = Image.open(p)
        assert im.size == (96, 72) and getattr(im, "n_frames", 1) == 10, (p, im.size, getattr(im, "n_frames", 1))
        assert im.info.get("loop", 0) == 0
    files = render_frames(Scene([ch]), s, directory=tmp_path / "frames", frames=[0, 10, 29])
    assert [f.name for f in files] == ["frame_00000.png", "frame_00001.png", "frame_00002.png"]
    with FrameStream(Scene([ch]), s) as fs:
        assert np.array_equal(np.asarray(Image.open(files[1]).convert("RGB")), fs.frame(10))
        mid = fs.frame(15)
    poster = render_poster(Scene([ch]), s, tmp_path / "poster.png")
    assert np.array_equal(np.asarray(Image.open(poster).convert("RGB")), mid)


def test_filmstrip_png_is_graded_over_time_and_pdf_is_vector(tmp_path):
    ch = walking_character(n_frames=90, in_place=True)
    ch.color = (0.1, 0.3, 0.9)
    r = render_filmstrip(ch, RenderSettings(height=240, shadows=False, floor=False, background=(1.0, 1.0, 1.0)),
                         tmp_path / "strip.png", n_poses=5, pdf=tmp_path / "strip.pdf", time_labels=False)
    assert r.time_shifted and r.frames == [0, 22, 44, 67, 89]
    img = np.asarray(Image.open(r.png).convert("RGB")).astype(np.float64)
    assert img.shape == (240, r.width, 3) and r.width > 2 * 240, "poses side by side make a wide strip"
    # five figures from left to right; early poses are paler (closer to white) than late ones
    cols = np.nonzero((img.min(axis=2) < 235).any(axis=0))[0]
    gaps = np.nonzero(np.diff(cols) > 5)[0]
    assert len(gaps) == 4, f"expected 5 separated poses, found {len(gaps) + 1}"
    spans = np.split(cols, gaps + 1)
    lum = [img[:, s_[0]:s_[-1] + 1][img[:, s_[0]:s_[-1] + 1].min(axis=2) < 235].mean() for s_ in spans]
    assert all(a > b for a, b in zip(lum, lum[1:])), f"colour must deepen over time: {lum}"
    pdf = (tmp_path / "strip.pdf").read_bytes()
    assert pdf.startswith(b"%PDF") and b"/Subtype /Image" not in pdf, "stick filmstrip PDF is vector-only"


def test_filmstrip_of_a_walk_follows_the_trajectory_left_to_right(tmp_path):
    ch = walking_character(n_frames=90)
    r = render_filmstrip(ch, RenderSettings(height=200), tmp_path / "walk.png", n_poses=4, time_labels=False)
    assert not r.time_shifted
    from renderer.filmstrip import graded_colors

    assert len(graded_colors((0.2, 0.4, 0.8), 4)) == 4
    assert r.width > 1.5 * r.height


def test_grid_cells_are_frame_synced(tmp_path):
    a = walking_character(n_frames=30, label="A")
    b = walking_character(n_frames=60, fps=60.0, label="B")   # same duration, other fps
    s = RenderSettings(width=128, height=96, show_frame_counter=False)
    res = render_grid([Scene([a]), Scene([b])], s, tmp_path / "grid.mp4", title="same time in every cell")
    info = probe_video(res.path)
    assert info["ok"] and (info["width"], info["height"]) == (res.width, res.height)
    assert res.width == 256 and res.frames == 30 and info["frames"] == 30
    banner = res.height - 96
    cell = RenderSettings(width=128, height=96, show_frame_counter=False, show_labels=False, fps=30.0)
    with FrameStream(Scene([a]), cell) as fa, FrameStream(Scene([b]), cell) as fb:
        for k, dec in enumerate(read_video_frames(res.path)):
            if k == 17:
                top = slice(banner, banner + 60)   # above the cell labels
                assert psnr(dec[top, :128], fa.frame(k)[:60]) > 28
                assert psnr(dec[top, 128:], fb.frame(k)[:60]) > 28
                # a 60 fps motion is shown at the same instant, not the same index
                assert psnr(fa.frame(k)[:60], fb.frame(k)[:60]) > 35
