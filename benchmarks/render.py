"""Rendering benchmark: flowreel's renderer vs matplotlib (MDM-style and best-case) vs pyrender.

Same motion (a real clip from ../shared/data, first --frames frames), same frame size, same frame
count, one process run (pyrender runs in a throwaway virtual environment, see --pyrender-python):

    python benchmarks/render.py                       # 512 and 1024, 120 frames, Bandai walk clip
    python benchmarks/render.py --sizes 512 --frames 60 --json out/bench_render.json
    python benchmarks/render.py --sizes 512 --stills docs/screenshots   # one frame, GL | raster, as PNG

Variants (--repeat runs of every measurement, the fastest kept)
  flowreel         renderer.render_video with all its defaults: FrameStream (instanced moderngl on
                   EGL; shadows, analytic edge AA) into renderer.encode.VideoWriter, pipelined (a
                   writer thread feeds ffmpeg, converting each frame to yuv420p with OpenCV, while the
                   next frame renders), x264 settings from
                   renderer.settings (H264_PRESET ultrafast, H264_TUNE animation, CRF 20, yuv420p,
                   +faststart)
  flowreel_raster  render_video with backend="raster" (numpy + OpenCV, no GL context; renderer/raster.py),
                   otherwise the defaults; flowreel_raster_*: unpipelined, x264 superfast / veryfast,
                   no shadows, rgb24_input (raw RGB into ffmpeg, its swscale converting: the previous writer),
                   cv_default_threads (OpenCV's own thread count instead of the engine's one);
                   flowreel_raster_grid4 / flowreel_grid4: a 4-character grid (render_grid,
                   2x2 cells of size/2, so the same frame size; mpl_best draws one character)
  flowreel_*       one lever changed: unpipelined (blocking writes), veryfast[_unpipelined] (the
                   previous default: x264 veryfast, no tune, blocking), superfast, ultrafast without
                   tune, x264 on 1 thread, 256² shadow map, no shadows, no floor, 4x MSAA, no AA,
                   llvmpipe with 1 / 2 rasteriser threads (LP_NUM_THREADS, own process; the default
                   rasterises in the calling thread, renderer.backend.LLVMPIPE_THREADS), OSMesa
  mpl_mdm          MDM's plot_3d_motion ported line by line (see _mdm_plot): every frame removes all
                   lines and collections of the mplot3d axes, resets view and limits, builds a new
                   floor polygon under the root, draws trajectory and kinematic chains; render+encode
                   is MDM's own FuncAnimation(...).save() through matplotlib's FFMpegWriter (which
                   draws each frame twice: draw_idle, then savefig into ffmpeg's stdin)
  mpl_mdm_canvas_draw  the same per-frame update, frames taken with canvas.draw() (the previous
                   "mpl_mdm"); mpl_mdm_x264_default: MDM with matplotlib's own x264 defaults
                   (medium, CRF 23), only to compare with the 16 fps of the reference notes
  mpl_best         matplotlib with artists created once and updated per frame (set_data_3d)
  mpl_best_flowreel_x264  mpl_best encoded with flowreel's x264 settings (not used for ratios)
  mpl_best_yuv_input  mpl_best piping yuv420p (OpenCV-converted, as flowreel's writer) instead of
                   RGB (not used for ratios: matplotlib's own writers pipe RGB(A))
  pyrender         pyrender 0.1.45 with its stock settings (OffscreenRenderer on EGL, MSAA 4x by
                   default), one node per sphere/cylinder, directional light with shadows

All matplotlib variants (benchmarks/render_mpl.py) encode with x264 -preset veryfast -crf 20
(render_mpl.MPL_X264), as before. For every
variant: render-only fps (frames to RGB arrays), render+encode fps (frames into ffmpeg), CPU ms per
frame of render only, of encode only (`encode_only` feeds pre-rendered frames to ffmpeg alone) and
of the whole render+encode run (this process incl. llvmpipe's threads + ffmpeg). The quality check
compares the default encode with the previous one (veryfast) and with the rendered frames (SSIM).
Results print as a table with ratios; --json writes them. The CPU load of other processes is
printed too because the machine may be shared.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))   # render_mpl beside this file

from render_mpl import mpl_best_frames, mpl_mdm_draw_frames, mpl_mdm_frames, mpl_mdm_save  # noqa: E402
DEFAULT_CLIP = REPO.parent / "shared" / "data" / "bandai2" / "data" / "dataset-2_walk_normal_001.bvh.gz"


# --------------------------------------------------------------------------------------------------
# shared helpers (numpy only, so the pyrender worker can run in a venv without the project)


def _ffmpeg_cmd(ffmpeg: str, w: int, h: int, fps: float, out: str, preset: str = "veryfast",
                tune: str | None = None, pix: str = "rgb24") -> list[str]:
    """H.264 CRF 20, yuv420p, +faststart, like renderer.encode.VideoWriter; the matplotlib variants
    always use preset veryfast without tune (as before), flowreel variants their own settings.
    pix: what goes into the pipe (rgb24, or yuv420p as the VideoWriter sends by default)."""
    return [ffmpeg, "-y", "-hide_banner", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", pix,
            "-s", f"{w}x{h}", "-framerate", f"{fps:g}", "-i", "-", "-an", "-c:v", "libx264", "-preset", preset,
            *(["-tune", tune] if tune else []),
            "-crf", "20", "-pix_fmt", "yuv420p", "-movflags", "+faststart", "-f", "mp4", out]


def cpu_clock() -> tuple[float, float]:
    """(CPU seconds of this process incl. its threads, CPU seconds of its finished children).

    CPU time is what the benchmark compares across variants: the machine may be shared, and wall
    time then depends on the other processes; CPU time per frame does much less."""
    import resource

    ch = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time(), ch.ru_utime + ch.ru_stime


def _timed_encode(frames_iter, ffmpeg: str, w: int, h: int, fps: float, preset: str = "veryfast",
                  tune: str | None = None, pix: str = "rgb24"):
    """Pipe frames into ffmpeg (blocking writes, no writer thread); returns (wall seconds, frames,
    CPU seconds of this process while producing (and, pix yuv420p, converting) the frames, CPU
    seconds of ffmpeg)."""
    fd, out = tempfile.mkstemp(suffix=".mp4")
    os.close(fd)
    c0, k0 = cpu_clock()
    t0 = time.perf_counter()
    proc = subprocess.Popen(_ffmpeg_cmd(ffmpeg, w, h, fps, out, preset, tune, pix), stdin=subprocess.PIPE)
    n = 0
    if pix == "yuv420p":
        import cv2
    for f in frames_iter:
        proc.stdin.write((cv2.cvtColor(f, cv2.COLOR_RGB2YUV_I420) if pix == "yuv420p" else f).tobytes())
        n += 1
    proc.stdin.close()
    rc = proc.wait()
    dt = time.perf_counter() - t0
    c1, k1 = cpu_clock()
    os.unlink(out)
    if rc != 0:
        raise RuntimeError("ffmpeg failed")
    return dt, n, c1 - c0, k1 - k0


def _edges(parents):
    return [(int(p), j) for j, p in enumerate(parents) if p >= 0]


# --------------------------------------------------------------------------------------------------
# pyrender worker (runs under --pyrender-python; imports only numpy, trimesh, pyrender)
def pyrender_worker(npz: str, size: int, shadows: bool, ffmpeg: str) -> dict:
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    import numpy as np
    import pyrender
    import trimesh

    d = np.load(npz, allow_pickle=False)
    P, parents, fps = d["positions"] / 100.0, d["parents"], float(d["fps"])  # metres for pyrender
    T, J, _ = P.shape
    r = 0.027
    scene = pyrender.Scene(bg_color=[0.93, 0.94, 0.96, 1.0], ambient_light=[0.3, 0.3, 0.3])
    sphere = pyrender.Mesh.from_trimesh(trimesh.creation.icosphere(subdivisions=2, radius=r), smooth=True)
    cyl_tm = trimesh.creation.cylinder(radius=0.62 * r, height=1.0, sections=16)
    cyl = pyrender.Mesh.from_trimesh(cyl_tm, smooth=False)
    floor = trimesh.creation.box(extents=[20, 0.02, 20])
    floor.visual.face_colors = [200, 202, 206, 255]
    scene.add(pyrender.Mesh.from_trimesh(floor, smooth=False), pose=np.array(
        [[1, 0, 0, 0], [0, 1, 0, -0.01], [0, 0, 1, 0], [0, 0, 0, 1]], float))
    jn = [scene.add(sphere) for _ in range(J)]
    edges = _edges(parents)
    bn = [scene.add(cyl) for _ in edges]
    light = pyrender.DirectionalLight(color=np.ones(3), intensity=3.0)
    lp = np.eye(4)
    lp[:3, :3] = trimesh.transformations.rotation_matrix(-1.0, [1, 0, 0.5])[:3, :3]
    scene.add(light, pose=lp)
    cam = pyrender.PerspectiveCamera(yfov=np.radians(35))
    cn = scene.add(cam)
    rend = pyrender.OffscreenRenderer(size, size)
    flags = pyrender.RenderFlags.SHADOWS_DIRECTIONAL if shadows else pyrender.RenderFlags.NONE

    def pose_frame(k):
        p = P[k]
        for j in range(J):
            m = np.eye(4)
            m[:3, 3] = p[j]
            scene.set_pose(jn[j], m)
        for (a, b), node in zip(edges, bn):
            d_ = p[b] - p[a]
            L = np.linalg.norm(d_) + 1e-9
            z = d_ / L
            x = np.cross(z, [0, 1, 0] if abs(z[1]) < 0.9 else [1, 0, 0])
            x /= np.linalg.norm(x)
            y = np.cross(z, x)
            m = np.eye(4)
            m[:3, :3] = np.stack([x, y, z * L], 1)
            m[:3, 3] = (p[a] + p[b]) / 2
            scene.set_pose(node, m)
        c = p.mean(0)
        eye = c + np.array([1.6, 0.8, 2.8])
        f = c - eye
        f /= np.linalg.norm(f)
        s_ = np.cross(f, [0, 1, 0])
        s_ /= np.linalg.norm(s_)
        u = np.cross(s_, f)
        m = np.eye(4)
        m[:3, :3] = np.stack([s_, u, -f], 1)
        m[:3, 3] = eye
        scene.set_pose(cn, m)

    def frames():
        for k in range(T):
            pose_frame(k)
            color, _ = rend.render(scene, flags=flags)
            yield np.ascontiguousarray(color[..., :3])

    list(frames())  # warm-up (shader compilation)
    t0 = time.perf_counter()
    c0 = time.process_time()
    n = sum(1 for _ in frames())
    render_s = time.perf_counter() - t0
    render_cpu = time.process_time() - c0
    enc_s, _, _, enc_cpu = _timed_encode(frames(), ffmpeg, size, size, fps)
    rend.delete()
    return {"render_fps": n / render_s, "render_encode_fps": n / enc_s, "frames": n,
            "render_cpu_ms": 1e3 * render_cpu / n, "encode_cpu_ms": 1e3 * enc_cpu / n}


# --------------------------------------------------------------------------------------------------
def load_clip(path: Path, frames: int):
    import numpy as np

    sys.path.insert(0, str(REPO))
    if path.is_file():
        from flowcore.batch.character import motion_to_character
        from flowcore.cli.render import load_motion_checked

        m = load_motion_checked(str(path))
        ch = motion_to_character(m, label=path.name)
        src = str(path)
    else:
        from devkit.synthetic import walking_character

        ch = walking_character(n_frames=frames)
        src = f"synthetic walk (clip {path} not found)"
    if ch.n_frames < frames:
        reps = -(-frames // ch.n_frames)
        ch.positions = np.concatenate([ch.positions] * reps)[:frames]
    ch.positions = ch.positions[:frames]
    if ch.contacts is not None:
        ch.contacts = np.resize(ch.contacts, (frames, ch.contacts.shape[1]))
    return ch, src


def _best(fn, repeat: int):
    """Run fn() `repeat` times; keep the run with the shortest wall time (the one least disturbed by
    other processes on a shared machine). fn returns a tuple starting with wall seconds."""
    runs = [fn() for _ in range(max(1, repeat))]
    return min(runs, key=lambda r: r[0])


def flowreel_variant(ch, size: int, ffmpeg: str, *, repeat: int = 3, pipelined: bool = True,
                     tune: str | None | bool = True, api: bool = False, input_format: str = "yuv420p",
                     **settings) -> dict:
    """render only: FrameStream frames to arrays; encode only: the pre-rendered frames piped into
    the same ffmpeg command (blocking writes); render+encode: FrameStream into
    renderer.encode.VideoWriter (pipelined: writer thread + bounded queue, else blocking writes),
    or with api=True renderer.render_video itself (the real API with all its defaults).
    tune=True: the renderer's default x264 tune (renderer.settings.H264_TUNE). input_format: what
    the VideoWriter pipes into ffmpeg (its default yuv420p, converted by OpenCV; or rgb24). Encode
    alone counts ffmpeg's CPU and this process's (the conversion and the pipe writes)."""
    from renderer import FrameStream, RenderSettings, Scene, render_video
    from renderer.encode import VideoWriter
    from renderer.settings import H264_TUNE

    tune = H264_TUNE if tune is True else (tune or None)
    s = RenderSettings(width=size, height=size, **settings)
    fs = FrameStream(Scene([ch]), s)
    fs.frame(0)
    frames: list = []

    def render_only():
        frames.clear()
        t0, c0 = time.perf_counter(), time.process_time()
        frames.extend(fs.frame(k) for k in range(fs.n_frames))
        return time.perf_counter() - t0, time.process_time() - c0

    render_s, render_cpu = _best(render_only, repeat)
    n = len(frames)
    enc_only, _, enc_py, enc_ff = _best(lambda: _timed_encode(iter(frames), ffmpeg, size, size, fs.fps, s.preset,
                                                              tune, input_format), repeat)
    enc_cpu = enc_py + enc_ff
    frames.clear()
    fs.close()

    def render_encode():
        with tempfile.TemporaryDirectory() as d:
            c0, k0 = cpu_clock()
            t0 = time.perf_counter()
            if api:
                render_video(Scene([ch]), s, Path(d) / "bench.mp4")
            else:
                with FrameStream(Scene([ch]), s) as f2, VideoWriter(Path(d) / "bench.mp4", f2.width, f2.height, f2.fps,
                                                                   crf=s.crf, preset=s.preset, tune=tune,
                                                                   pipelined=pipelined,
                                                                   input_format=input_format) as vw:
                    for img in f2:
                        vw.write(img)
            dt = time.perf_counter() - t0
            c1, k1 = cpu_clock()
        return dt, (c1 - c0) + (k1 - k0)

    enc_s, total_cpu = _best(render_encode, repeat)
    return {"render_fps": n / render_s, "render_encode_fps": n / enc_s, "encode_only_fps": n / enc_only,
            "render_cpu_ms": 1e3 * render_cpu / n, "encode_cpu_ms": 1e3 * enc_cpu / n,
            "total_cpu_ms": 1e3 * total_cpu / n,
            "render_ms_per_frame": 1e3 * render_s / n, "encode_ms_per_frame": 1e3 * enc_only / n, "frames": n,
            "pipelined": bool(pipelined or api), "input": input_format,
            "x264": f"{s.preset}" + (f" tune {tune}" if tune else ""),
            "settings": {k: v for k, v in settings.items()}}


def grid_variant(ch, size: int, ffmpeg: str, *, repeat: int = 3, cells: int = 4, **settings) -> dict:
    """A 2x2 grid of `cells` characters (the clip at four time offsets), each cell size/2 x size/2,
    so the frame is size x size like the single-character rows (and mpl_best draws one character:
    the ratios against it are conservative). render only: the four FrameStreams' frames tiled into
    arrays; encode only: those frames into ffmpeg; render+encode: renderer.render_grid itself
    (labels, pipelined writer, the renderer's x264 settings)."""
    import dataclasses

    import numpy as np

    from renderer import FrameStream, RenderSettings, Scene, render_grid
    from renderer.settings import H264_TUNE

    half = size // 2
    s = RenderSettings(width=half, height=half, **settings)
    chars = []
    for i in range(cells):
        sh = (i * ch.n_frames) // cells
        chars.append(dataclasses.replace(ch, positions=np.roll(ch.positions, -sh, axis=0), label=f"cell {i + 1}",
                                         contacts=None if ch.contacts is None else np.roll(ch.contacts, -sh, axis=0)))
    scenes = [Scene([c]) for c in chars]
    streams = [FrameStream(sc, s.replace(show_labels=False)) for sc in scenes]
    for f in streams:
        f.frame(0)
    n = min(f.n_frames for f in streams)
    frames: list = []

    def render_only():
        frames.clear()
        t0, c0 = time.perf_counter(), time.process_time()
        for k in range(n):
            t = [f.frame(k) for f in streams]
            frames.append(np.concatenate([np.concatenate(t[0:2], axis=1), np.concatenate(t[2:4], axis=1)], axis=0))
        return time.perf_counter() - t0, time.process_time() - c0

    render_s, render_cpu = _best(render_only, repeat)
    h, w = frames[0].shape[:2]
    enc_only, _, enc_py, enc_ff = _best(lambda: _timed_encode(iter(frames), ffmpeg, w, h, ch.fps, s.preset,
                                                              H264_TUNE, "yuv420p"), repeat)
    enc_cpu = enc_py + enc_ff
    frames.clear()
    for f in streams:
        f.close()

    def render_encode():
        with tempfile.TemporaryDirectory() as d:
            c0, k0 = cpu_clock()
            t0 = time.perf_counter()
            res = render_grid(scenes, s, Path(d) / "grid.mp4")
            dt = time.perf_counter() - t0
            c1, k1 = cpu_clock()
        return dt, (c1 - c0) + (k1 - k0), res.frames

    enc_s, total_cpu, n2 = _best(render_encode, repeat)
    return {"render_fps": n / render_s, "render_encode_fps": n2 / enc_s, "encode_only_fps": n / enc_only,
            "render_cpu_ms": 1e3 * render_cpu / n, "encode_cpu_ms": 1e3 * enc_cpu / n,
            "total_cpu_ms": 1e3 * total_cpu / n2, "render_ms_per_frame": 1e3 * render_s / n,
            "encode_ms_per_frame": 1e3 * enc_only / n, "frames": n2, "size": [w, h], "pipelined": True,
            "x264": f"{s.preset}" + (f" tune {H264_TUNE}" if H264_TUNE else "") + " 2x2",
            "settings": {"cells": cells, **settings}}


def flowreel_subprocess(ch, size: int, env: dict, **kw) -> dict:
    """flowreel_variant in a fresh process with extra environment variables (e.g. LP_NUM_THREADS,
    which llvmpipe reads once per process)."""
    import numpy as np

    fd, npz = tempfile.mkstemp(suffix=".npz")
    os.close(fd)
    np.savez(npz, positions=ch.positions, parents=np.asarray(ch.parents), fps=ch.fps)
    try:
        out = subprocess.run([sys.executable, __file__, "--flowreel-worker", npz, str(size), json.dumps(kw)],
                             capture_output=True, text=True, timeout=900, env={**os.environ, **env})
    finally:
        os.unlink(npz)
    if out.returncode != 0:
        return {"error": out.stderr.strip().splitlines()[-1] if out.stderr.strip() else f"exit {out.returncode}"}
    r = json.loads(out.stdout.strip().splitlines()[-1])
    r["env"] = env
    return r


def flowreel_worker(npz: str, size: int, kw: dict) -> dict:
    import numpy as np

    sys.path.insert(0, str(REPO))
    from renderer import Character
    from renderer.encode import ffmpeg_exe

    d = np.load(npz)
    ch = Character(d["positions"], d["parents"], fps=float(d["fps"]))
    return flowreel_variant(ch, size, ffmpeg_exe(), **kw)


def mpl_variant(gen, P, parents, size: int, ffmpeg: str, fps: float, repeat: int = 3, save=None,
                preset: str = "veryfast", tune: str | None = None, pix: str = "rgb24") -> dict:
    """render only: the generator's frames to arrays; encode only: those frames piped into ffmpeg
    (x264 veryfast CRF 20, as before); render+encode: the generator piped into the same command
    (blocking writes: matplotlib draws while ffmpeg encodes the previous frame, as in
    FuncAnimation.save), or `save(...)` (the variant's own saving code) when given."""
    frames: list = []

    def render_only():
        frames.clear()
        t0, c0 = time.perf_counter(), time.process_time()
        frames.extend(gen(P, parents, size))
        return time.perf_counter() - t0, time.process_time() - c0

    render_s, render_cpu = _best(render_only, repeat)
    h, w = frames[0].shape[:2]
    n = len(frames)
    enc_only, _, enc_py, enc_cpu = _best(lambda: _timed_encode(iter(frames), ffmpeg, w, h, fps, preset, tune, pix),
                                         repeat)
    if pix != "rgb24":
        enc_cpu += enc_py    # the conversion, counted as for the flowreel rows
    frames.clear()
    if save is not None:
        def saved():
            c0, k0 = cpu_clock()
            t0 = time.perf_counter()
            m = save(P, parents, size, ffmpeg, fps)
            dt = time.perf_counter() - t0
            c1, k1 = cpu_clock()
            return dt, m, c1 - c0, k1 - k0

        enc_s, n, c, k = _best(saved, repeat)
    else:
        enc_s, n, c, k = _best(lambda: _timed_encode(gen(P, parents, size), ffmpeg, w, h, fps, preset, tune, pix),
                               repeat)
    return {"render_fps": n / render_s, "render_encode_fps": n / enc_s, "encode_only_fps": n / enc_only,
            "render_cpu_ms": 1e3 * render_cpu / n, "encode_cpu_ms": 1e3 * enc_cpu / n,
            "total_cpu_ms": 1e3 * (c + k) / n, "render_ms_per_frame": 1e3 * render_s / n, "frames": n,
            "size": [w, h], "pipelined": False, "input": pix, "x264": preset + (f" tune {tune}" if tune else "")}


def quality_check(ch, size: int, ffmpeg: str, out_dir: Path | None, backend: str = "gl",
                  presets: tuple = ()) -> dict:
    """SSIM (ffmpeg's ssim filter, all planes) of the default encode against the previous default
    (x264 veryfast, no tune) and of both against the rendered frames; file sizes; with out_dir,
    frame 60 of each decoded video as PNG (to look at). `backend`: who draws the frames; `presets`:
    further x264 presets (no tune) measured the same way (SSIM against the frames, kB)."""
    import re

    from renderer import FrameStream, RenderSettings, Scene
    from renderer.encode import VideoWriter
    from renderer.settings import H264_PRESET, H264_TUNE

    res: dict = {}
    with tempfile.TemporaryDirectory() as d:
        src = Path(d) / "src.rgb"
        with FrameStream(Scene([ch]), RenderSettings(width=size, height=size, backend=backend)) as fs, \
                open(src, "wb") as f:
            frames = [fs.frame(k) for k in range(fs.n_frames)]
            for img in frames:
                f.write(img.tobytes())
            fps = fs.fps
        paths = {}
        for name, preset, tune in (("default", H264_PRESET, H264_TUNE), ("veryfast", "veryfast", None),
                                   *((p, p, None) for p in presets if p != "veryfast")):
            paths[name] = Path(d) / f"{name}.mp4"
            with VideoWriter(paths[name], size, size, fps, preset=preset, tune=tune) as vw:
                for img in frames:
                    vw.write(img)
            res[f"{name}_kB"] = round(paths[name].stat().st_size / 1024)
        raw = ["-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{size}x{size}", "-framerate", f"{fps:g}", "-i", str(src)]

        def ssim(a: Path, b: list[str]) -> float:
            r = subprocess.run([ffmpeg, "-hide_banner", "-i", str(a), *b, "-lavfi", "[0:v][1:v]ssim", "-f", "null", "-"],
                               capture_output=True, text=True)
            m = re.search(r"All:([\d.]+)", r.stderr)
            return float(m.group(1)) if m else float("nan")

        res["ssim_default_vs_veryfast"] = ssim(paths["default"], ["-i", str(paths["veryfast"])])
        res["ssim_default_vs_frames"] = ssim(paths["default"], raw)
        for name in paths:
            if name != "default":
                res[f"ssim_{name}_vs_frames"] = ssim(paths[name], raw)
        res["backend"] = backend
        res["default_x264"] = f"{H264_PRESET}" + (f" tune {H264_TUNE}" if H264_TUNE else "") + " crf 20"
        if out_dir is not None:
            out_dir.mkdir(parents=True, exist_ok=True)
            for name, pth in paths.items():
                subprocess.run([ffmpeg, "-y", "-hide_banner", "-loglevel", "error", "-i", str(pth), "-vf",
                                "select=eq(n\\,60)", "-frames:v", "1", str(out_dir / f"{name}_f060.png")], check=True)
    return res


def pyrender_variant(python: str, ch, size: int, shadows: bool, ffmpeg: str) -> dict:
    import numpy as np

    fd, npz = tempfile.mkstemp(suffix=".npz")
    os.close(fd)
    np.savez(npz, positions=ch.positions, parents=np.asarray(ch.parents), fps=ch.fps)
    try:
        out = subprocess.run([python, __file__, "--pyrender-worker", npz, str(size), str(int(shadows)), ffmpeg],
                             capture_output=True, text=True, timeout=1800)
    finally:
        os.unlink(npz)
    if out.returncode != 0:
        return {"error": out.stderr.strip().splitlines()[-1] if out.stderr.strip() else f"exit {out.returncode}"}
    return json.loads(out.stdout.strip().splitlines()[-1])


def _merge_best(old: dict | None, new: dict) -> dict:
    """Best of two measurements of one variant: highest fps, lowest CPU ms (errors never win)."""
    if old is None or "error" in old:
        return dict(new)
    if "error" in new:
        return old
    out = dict(old)
    for k, v in new.items():
        if isinstance(v, (int, float)) and not isinstance(v, bool) and k in old:
            out[k] = max(old[k], v) if k.endswith("_fps") else min(old[k], v) if k.endswith("_ms") or k.endswith("_cpu_ms") else v
    out["rounds"] = old.get("rounds", 1) + 1
    return out


def _one_round(ch, P, parents, size: int, ffmpeg: str, skip: set, args) -> dict:
    """Every variant once (repeat=1)."""
    from renderer.backend import get_backend

    res: dict = {}
    fr = dict(repeat=1)
    # the default path: renderer.render_video with every default (pipelined writer, x264 settings
    # from renderer.settings: ultrafast + tune animation, shadows, edge AA)
    res["flowreel"] = flowreel_variant(ch, size, ffmpeg, api=True, **fr)
    # the raster backend (numpy + OpenCV, no GL; renderer/raster.py): the default as render_video
    # draws it, then its encoder levers (x264 presets re-measured on raster frames)
    res["flowreel_raster"] = flowreel_variant(ch, size, ffmpeg, api=True, backend="raster", **fr)
    if "raster_levers" not in skip:
        # the previous writer input: raw RGB, ffmpeg's swscale converting to yuv420p
        res["flowreel_raster_rgb24_input"] = flowreel_variant(ch, size, ffmpeg, input_format="rgb24",
                                                              backend="raster", **fr)
        res["flowreel_raster_unpipelined"] = flowreel_variant(ch, size, ffmpeg, pipelined=False, backend="raster",
                                                              **fr)
        res["flowreel_raster_superfast"] = flowreel_variant(ch, size, ffmpeg, preset="superfast", backend="raster",
                                                            **fr)
        res["flowreel_raster_veryfast"] = flowreel_variant(ch, size, ffmpeg, preset="veryfast", tune=None,
                                                           backend="raster", **fr)
        res["flowreel_raster_no_shadows"] = flowreel_variant(ch, size, ffmpeg, shadows=False, backend="raster", **fr)
        # OpenCV's own thread count instead of the raster engine's one thread (renderer/raster.py)
        res["flowreel_raster_cv_default_threads"] = _with_cv_threads(
            size, lambda: flowreel_variant(ch, size, ffmpeg, backend="raster", **fr))
    # a 4-character grid (2x2 cells of size/2: the same frame size), raster and GL, through render_grid
    if "grid" not in skip:
        res["flowreel_raster_grid4"] = grid_variant(ch, size, ffmpeg, backend="raster", **fr)
        res["flowreel_grid4"] = grid_variant(ch, size, ffmpeg, backend="gl", **fr)
    if "gl_levers" in skip:
        return _mpl_rounds(res, ch, P, parents, size, ffmpeg, skip, args)
    res["flowreel_unpipelined"] = flowreel_variant(ch, size, ffmpeg, pipelined=False, **fr)
    res["flowreel_veryfast"] = flowreel_variant(ch, size, ffmpeg, preset="veryfast", tune=None, **fr)
    res["flowreel_veryfast_unpipelined"] = flowreel_variant(ch, size, ffmpeg, preset="veryfast", tune=None,
                                                            pipelined=False, **fr)   # = the previous default
    res["flowreel_superfast"] = flowreel_variant(ch, size, ffmpeg, preset="superfast", **fr)
    res["flowreel_ultrafast_no_tune"] = flowreel_variant(ch, size, ffmpeg, tune=None, **fr)
    res["flowreel_x264_1_thread"] = flowreel_variant(ch, size, ffmpeg, encoder_threads=1, **fr)
    res["flowreel_shadow_map_256"] = flowreel_variant(ch, size, ffmpeg, shadow_map_size=256, **fr)
    res["flowreel_no_shadows"] = flowreel_variant(ch, size, ffmpeg, shadows=False, **fr)
    res["flowreel_no_floor"] = flowreel_variant(ch, size, ffmpeg, floor=False, **fr)
    res["flowreel_msaa"] = flowreel_variant(ch, size, ffmpeg, aa="msaa", **fr)
    res["flowreel_no_aa"] = flowreel_variant(ch, size, ffmpeg, aa="none", **fr)
    if "lp" not in skip:
        # the default rasterises in the calling thread (renderer.backend.LLVMPIPE_THREADS = "0")
        res["flowreel_llvmpipe_1_thread"] = flowreel_subprocess(ch, size, {"LP_NUM_THREADS": "1"}, **fr)
        res["flowreel_llvmpipe_2_threads"] = flowreel_subprocess(ch, size, {"LP_NUM_THREADS": "2"}, **fr)
    if "osmesa" not in skip:
        try:
            get_backend("osmesa")   # raises where OSMesa is missing
            res["flowreel_osmesa"] = flowreel_variant(ch, size, ffmpeg, platform="osmesa", **fr)
        except Exception as exc:  # OSMesa missing: report, keep going
            res["flowreel_osmesa"] = {"error": str(exc)}
    return _mpl_rounds(res, ch, P, parents, size, ffmpeg, skip, args)


def _with_cv_threads(size: int, fn):
    """fn() with OpenCV at its default thread count (-1), then back to the raster engine's 1."""
    import cv2

    from renderer.raster import get_raster_engine

    get_raster_engine(size, size)   # made now, so that making it does not set 1 thread inside fn
    cv2.setNumThreads(-1)
    try:
        return fn()
    finally:
        cv2.setNumThreads(1)


def _mpl_rounds(res: dict, ch, P, parents, size: int, ffmpeg: str, skip: set, args) -> dict:
    """The matplotlib and pyrender variants of a round (added to `res`)."""
    if "mpl_mdm" not in skip:
        res["mpl_mdm"] = mpl_variant(mpl_mdm_frames, P, parents, size, ffmpeg, ch.fps, 1, save=mpl_mdm_save)
    if "mpl_mdm" not in skip and "mpl_extra" not in skip:
        res["mpl_mdm_canvas_draw"] = mpl_variant(mpl_mdm_draw_frames, P, parents, size, ffmpeg, ch.fps, 1)
        # MDM exactly as shipped encodes with matplotlib's defaults (x264 medium, CRF 23): for the
        # comparison with the 16 fps of the reference notes only, not for the ratios
        mdm_default = mpl_variant(mpl_mdm_frames, P, parents, size, ffmpeg, ch.fps, 1,
                                  save=lambda *a: mpl_mdm_save(*a, x264=[]))
        mdm_default["x264"] = "medium crf 23 (mpl default)"
        res["mpl_mdm_x264_default"] = mdm_default
    if "mpl_best" not in skip:
        res["mpl_best"] = mpl_variant(mpl_best_frames, P, parents, size, ffmpeg, ch.fps, 1)
    if "mpl_best" not in skip and "mpl_extra" not in skip:
        # not for the ratios (matplotlib keeps its encoder settings): mpl_best with flowreel's x264
        from renderer.settings import H264_PRESET, H264_TUNE
        res["mpl_best_flowreel_x264"] = mpl_variant(mpl_best_frames, P, parents, size, ffmpeg, ch.fps, 1,
                                                    preset=H264_PRESET, tune=H264_TUNE)
        # also not for the ratios: mpl_best given flowreel's writer input too (OpenCV yuv420p into the pipe)
        res["mpl_best_yuv_input"] = mpl_variant(mpl_best_frames, P, parents, size, ffmpeg, ch.fps, 1, pix="yuv420p")
    if "pyrender" not in skip:
        if Path(args.pyrender_python).exists():
            res["pyrender"] = pyrender_variant(args.pyrender_python, ch, size, True, ffmpeg)
            res["pyrender_no_shadows"] = pyrender_variant(args.pyrender_python, ch, size, False, ffmpeg)
        else:
            res["pyrender"] = {"error": f"skipped: {args.pyrender_python} not found (python -m venv "
                                        f"/tmp/pyrender-venv && /tmp/pyrender-venv/bin/pip install pyrender 'numpy<2')"}
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clip", type=Path, default=DEFAULT_CLIP)
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--sizes", default="512,1024")
    ap.add_argument("--pyrender-python", default=str(Path(tempfile.gettempdir()) / "pyrender-venv" / "bin" / "python"),
                    help="python of a throwaway venv with `pip install pyrender 'numpy<2'` (skipped if missing)")
    ap.add_argument("--skip", default="", help="comma-separated variants to skip (mpl_mdm, mpl_best, pyrender, lp, "
                                               "osmesa, quality, gl_levers = the GL rows other than the default, "
                                               "raster_levers, grid, mpl_extra = the matplotlib rows not "
                                               "used for ratios)")
    ap.add_argument("--repeat", type=int, default=3, help="rounds over all variants; per variant the best fps "
                                                          "and the lowest CPU ms of the rounds are kept")
    ap.add_argument("--frames-dir", type=Path, default=None, help="write frame 60 of the default and the veryfast "
                                                                  "encode as PNG here (quality check)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--profile", action="store_true",
                    help="only print flowreel's CPU ms per frame per GL stage (Engine.profile) and exit")
    ap.add_argument("--stills", type=Path, default=None,
                    help="only write frame --still-frame of the clip drawn by GL and by raster side by side (GL left) "
                         "at the first --sizes size, stick and mannequin, as DIR/raster-vs-gl-<style>.png, and exit")
    ap.add_argument("--still-frame", type=int, default=60)
    args = ap.parse_args(argv)

    sys.path.insert(0, str(REPO))
    import numpy as np
    from renderer.backend import get_backend
    from renderer.encode import ffmpeg_exe

    ffmpeg = ffmpeg_exe()
    ch, src = load_clip(args.clip, args.frames)
    backend = get_backend("egl")
    skip = {s.strip() for s in args.skip.split(",") if s.strip()}
    load = os.getloadavg()
    print(f"clip: {src}, {ch.n_frames} frames, {ch.n_joints} joints; GL: {backend.platform} {backend.renderer}; "
          f"cpus: {os.cpu_count()}; load average before: {load[0]:.2f}")
    results: dict = {"clip": src, "frames": ch.n_frames, "joints": ch.n_joints, "gl": backend.describe(),
                     "load_before": load, "sizes": {}}
    P, parents = ch.positions, np.asarray(ch.parents)
    if args.stills is not None:
        write_stills(args.clip, int(args.sizes.split(",")[0]), args.still_frame, args.stills)
        return 0
    if args.profile:
        from renderer import FrameStream, RenderSettings, Scene

        for size in [int(s) for s in args.sizes.split(",")]:
            for aa, be in (("edge", "gl"), ("msaa", "gl"), ("edge", "raster")):
                with FrameStream(Scene([ch]), RenderSettings(width=size, height=size, aa=aa, backend=be),
                                 text=False) as fs:
                    fs.frame(0)
                    fs.engine.profile = {}
                    for k in range(fs.n_frames):
                        fs.frame(k, text=False)     # as render_video draws them (raster: look-ahead)
                    prof, fs.engine.profile = fs.engine.profile, None
                total = 1e3 * sum(prof.values()) / fs.n_frames
                stages = "  ".join(f"{k} {1e3 * v / fs.n_frames:.2f}" for k, v in prof.items())
                print(f"{size}x{size} {be} aa={aa}: {total:.2f} ms/frame CPU | {stages}")
        return 0
    rep = args.repeat
    for size in [int(s) for s in args.sizes.split(",")]:
        # Rounds: every variant once per round, --repeat rounds, the best of each number kept. Load
        # from other processes then hits all variants alike instead of whichever ran during a burst.
        res: dict = {}
        for rnd in range(max(1, rep)):
            one = _one_round(ch, P, parents, size, ffmpeg, skip, args)
            for name, r in one.items():
                res[name] = _merge_best(res.get(name), r)
            print(f"  round {rnd + 1}/{rep} done, load average {os.getloadavg()[0]:.2f}", flush=True)
        if "quality" not in skip:
            results.setdefault("quality", {})[size] = quality_check(
                ch, size, ffmpeg, args.frames_dir / str(size) if args.frames_dir else None)
            # the x264 presets re-measured on raster frames (SSIM against the frames, file size)
            results.setdefault("quality_raster", {})[size] = quality_check(
                ch, size, ffmpeg, args.frames_dir / f"{size}_raster" if args.frames_dir else None, backend="raster",
                presets=("superfast", "veryfast", "faster"))
        results["sizes"][size] = res
        _print_table(size, res, results.get("quality", {}).get(size))
        if results.get("quality_raster", {}).get(size):
            print(f"  quality (raster frames): {results['quality_raster'][size]}")
    results["load_after"] = os.getloadavg()
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=1))
        print(f"wrote {args.json}")
    return 0


def write_stills(clip: Path, size: int, frame: int, out_dir: Path) -> None:
    """The same frame of the clip (captioned, labelled, as render_video draws it) from both backends,
    GL left and raster right at the same size, one PNG per style; prints the SSIM of each pair."""
    import numpy as np
    from PIL import Image
    from skimage.metrics import structural_similarity

    from flowcore.batch.character import motion_to_character
    from flowcore.cli.render import load_motion_checked
    from renderer import FrameStream, RenderSettings, Scene

    out_dir.mkdir(parents=True, exist_ok=True)
    m = load_motion_checked(str(clip))
    for style in ("stick", "mannequin"):
        ch = motion_to_character(m, label="bandai walk", style=style)
        imgs = []
        for be in ("gl", "raster"):
            with FrameStream(Scene([ch], caption="a person walks"),
                             RenderSettings(width=size, height=size, backend=be)) as fs:
                imgs.append(fs.frame(frame))
        path = out_dir / f"raster-vs-gl-{style}.png"
        Image.fromarray(np.concatenate(imgs, axis=1)).save(path, optimize=True)
        ssim = structural_similarity(imgs[0], imgs[1], channel_axis=2, data_range=255)
        print(f"{path}: frame {frame}, {size}x{size} each, GL left, raster right, SSIM {ssim:.3f}")


def _print_table(size: int, res: dict, quality: dict | None = None) -> None:
    best, mdm = res.get("mpl_best", {}), res.get("mpl_mdm", {})
    print(f"\n{size}x{size}: wall fps (render only | render+encode); CPU ms per frame (render alone + encode alone;"
          f" whole render+encode run incl. ffmpeg); render+encode wall fps over mpl_best and mpl_mdm; CPU ratio"
          f" over mpl_best (total of the render+encode runs)")
    for name, r in res.items():
        if "error" in r:
            print(f"  {name:30s} {r['error']}")
            continue
        ratios = ""
        for ref in (best, mdm):
            ratios += f" {'x%.2f' % (r['render_encode_fps'] / ref['render_encode_fps']) if ref.get('render_encode_fps') else '':>6s}"
        cpu = f"x{best['total_cpu_ms'] / r['total_cpu_ms']:.2f}" if best.get("total_cpu_ms") and r.get("total_cpu_ms") else ""
        tot = f"{r['total_cpu_ms']:5.1f}" if "total_cpu_ms" in r else "    -"
        pipe = "pipe" if r.get("pipelined") else "    "
        print(f"  {name:30s} {r['render_fps']:7.1f} | {r['render_encode_fps']:6.1f}   cpu {r['render_cpu_ms']:5.1f}"
              f" + {r['encode_cpu_ms']:4.1f}; {tot} ms  {pipe} {r.get('x264', ''):24s}{ratios} {cpu:>6s}")
    if quality:
        print(f"  quality: {quality}")


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--pyrender-worker":
        npz, size, shadows, ff = sys.argv[2], int(sys.argv[3]), bool(int(sys.argv[4])), sys.argv[5]
        print(json.dumps(pyrender_worker(npz, size, shadows, ff)))
        sys.exit(0)
    if len(sys.argv) > 1 and sys.argv[1] == "--flowreel-worker":
        print(json.dumps(flowreel_worker(sys.argv[2], int(sys.argv[3]), json.loads(sys.argv[4]))))
        sys.exit(0)
    sys.exit(main())
