"""Rendering benchmark: flowreel's renderer vs matplotlib (MDM-style and best-case) vs pyrender.

Same motion (a real clip from ../shared/data, first --frames frames), same frame size, same frame
count, one process run (pyrender runs in a throwaway virtual environment, see --pyrender-python):

    python benchmarks/render.py                       # 512 and 1024, 120 frames, Bandai walk clip
    python benchmarks/render.py --sizes 512 --frames 60 --json out/bench_render.json

Variants
  flowreel         renderer.FrameStream (instanced moderngl on EGL; shadows, analytic edge AA) and
                   renderer.render_video into ffmpeg/libx264 (veryfast, CRF 20, yuv420p, +faststart);
                   variants: 4x MSAA, no shadows, no AA, x264 ultrafast, OSMesa instead of EGL
  mpl_mdm          matplotlib mplot3d written the way MDM/SnapMoGen's plot_3d_motion works: every
                   frame clears the axes and redraws floor plane and kinematic chains (fixed for
                   matplotlib 3.x: `ax.lines = []` became line.remove(); computed_zorder=False)
  mpl_best         matplotlib with artists created once and updated per frame (set_data_3d)
  pyrender         pyrender 0.1.45 with its stock settings (OffscreenRenderer on EGL, MSAA 4x by
                   default), one node per sphere/cylinder, directional light with shadows

For every variant: render-only fps (frames to RGB arrays) and render+encode fps (the same frames
piped into the same ffmpeg command). `encode_only` feeds pre-rendered frames to ffmpeg alone.
Results print as a table with ratios; --json writes them. Times are wall clock; the CPU load of
other processes is printed too because the machine may be shared.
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
DEFAULT_CLIP = REPO.parent / "shared" / "data" / "bandai2" / "data" / "dataset-2_walk_normal_001.bvh.gz"


# --------------------------------------------------------------------------------------------------
# shared helpers (numpy only, so the pyrender worker can run in a venv without the project)
def _ffmpeg_cmd(ffmpeg: str, w: int, h: int, fps: float, out: str, preset: str = "veryfast") -> list[str]:
    """The same encoder settings as renderer.encode.VideoWriter (H.264, CRF 20, yuv420p, +faststart)."""
    return [ffmpeg, "-y", "-hide_banner", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24",
            "-s", f"{w}x{h}", "-framerate", f"{fps:g}", "-i", "-", "-an", "-c:v", "libx264", "-preset", preset,
            "-crf", "20", "-pix_fmt", "yuv420p", "-movflags", "+faststart", "-f", "mp4", out]


def cpu_clock() -> tuple[float, float]:
    """(CPU seconds of this process incl. its threads, CPU seconds of its finished children).

    CPU time is what the benchmark compares across variants: the machine may be shared, and wall
    time then depends on the other processes; CPU time per frame does much less."""
    import resource

    ch = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time(), ch.ru_utime + ch.ru_stime


def _timed_encode(frames_iter, ffmpeg: str, w: int, h: int, fps: float, preset: str = "veryfast"):
    """Pipe frames into ffmpeg; returns (wall seconds, frames, CPU seconds of this process while
    producing the frames, CPU seconds of ffmpeg)."""
    fd, out = tempfile.mkstemp(suffix=".mp4")
    os.close(fd)
    c0, k0 = cpu_clock()
    t0 = time.perf_counter()
    proc = subprocess.Popen(_ffmpeg_cmd(ffmpeg, w, h, fps, out, preset), stdin=subprocess.PIPE)
    n = 0
    for f in frames_iter:
        proc.stdin.write(f.tobytes())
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
# matplotlib variants
def _mpl_figure(size: int):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(size / 100.0, size / 100.0), dpi=100)
    ax = fig.add_subplot(111, projection="3d", computed_zorder=False)
    return plt, fig, ax


def _canvas_rgb(fig):
    import numpy as np

    fig.canvas.draw()
    buf = np.asarray(fig.canvas.buffer_rgba())
    return np.ascontiguousarray(buf[..., :3])


def mpl_mdm_frames(P, parents, size):
    """MDM/SnapMoGen plot_3d_motion: per frame, clear everything and redraw plane + chains."""
    import numpy as np
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    plt, fig, ax = _mpl_figure(size)
    data = P.copy() / 100.0 * 1.3  # MDM scales positions to the plot radius
    mins, maxs = data.min(axis=(0, 1)), data.max(axis=(0, 1))
    height_offset = mins[1]
    data[:, :, 1] -= height_offset
    traj = data[:, 0, [0, 2]]
    data[..., 0] -= data[:, 0:1, 0]
    data[..., 2] -= data[:, 0:1, 2]
    radius = 3.0
    chains = _chains(parents)
    colors = ["#DD5A37", "#D69E00", "#B75A39", "#FF6D00", "#DDB50E"]
    try:
        for index in range(P.shape[0]):
            # MDM: `ax.lines = []; ax.collections = []` (a read-only property in matplotlib >= 3.5)
            for artist in list(ax.lines) + list(ax.collections):
                artist.remove()
            ax.view_init(elev=120, azim=-90)
            ax.set_xlim3d([-radius / 2, radius / 2])
            ax.set_ylim3d([0, radius])
            ax.set_zlim3d([-radius / 3.0, radius * 2 / 3.0])
            ax.grid(False)
            minx, maxx = mins[0] - traj[index, 0], maxs[0] - traj[index, 0]
            minz, maxz = mins[2] - traj[index, 1], maxs[2] - traj[index, 1]
            verts = [[minx, 0, minz], [minx, 0, maxz], [maxx, 0, maxz], [maxx, 0, minz]]
            plane = Poly3DCollection([verts])
            plane.set_facecolor((0.5, 0.5, 0.5, 0.5))
            ax.add_collection3d(plane)
            if index > 1:
                ax.plot3D(traj[:index, 0] - traj[index, 0], np.zeros_like(traj[:index, 0]),
                          traj[:index, 1] - traj[index, 1], linewidth=1.0, color="blue")
            for i, (chain, color) in enumerate(zip(chains, colors * 4)):
                lw = 4.0 if i < 5 else 2.0
                ax.plot3D(data[index, chain, 0], data[index, chain, 1], data[index, chain, 2], linewidth=lw,
                          color=color)
            plt.axis("off")
            ax.set_xticklabels([])
            ax.set_yticklabels([])
            ax.set_zticklabels([])
            yield _canvas_rgb(fig)
    finally:
        plt.close(fig)


def mpl_best_frames(P, parents, size):
    """matplotlib at its best: artists created once and updated per frame (set_data_3d, set_verts);
    same content as flowreel's frame where matplotlib can draw it: checker floor around the
    character (8 x 8 tiles of 50 cm), root trail, bones coloured per chain, joints (no shadows)."""
    import numpy as np
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    plt, fig, ax = _mpl_figure(size)
    data = P / 100.0
    ax.view_init(elev=15, azim=-60)
    ax.set_axis_off()
    chains = _chains(parents)
    colors = ["#2f6fd6", "#d6632f", "#1f8f4f", "#8f2f8f", "#b0a020"]
    n, tile = 8, 0.5
    ii, jj = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    tcol = np.where(((ii + jj) % 2 == 0).reshape(-1, 1), [[0.87, 0.88, 0.9, 1.0]], [[0.77, 0.79, 0.82, 1.0]])
    floor = Poly3DCollection([np.zeros((4, 3))] * (n * n), facecolors=tcol, edgecolors="none")
    ax.add_collection3d(floor)
    trail = ax.plot([], [], [], lw=1.5, color="#5b8fe0")[0]
    lines = [ax.plot([], [], [], lw=3.0, color=colors[i % len(colors)], solid_capstyle="round")[0]
             for i in range(len(chains))]
    pts = ax.plot([], [], [], "o", ms=4, color="#333333")[0]
    base = np.stack([ii.ravel(), jj.ravel()], axis=1) * tile - n * tile / 2
    quad = np.array([[0, 0], [tile, 0], [tile, tile], [0, tile]])
    r = 1.1
    try:
        for k in range(P.shape[0]):
            p = data[k]
            c = p[0]
            ax.set_xlim(c[0] - r, c[0] + r)
            ax.set_ylim(c[2] - r, c[2] + r)
            ax.set_zlim(0, 2 * r)
            o = np.floor(c[[0, 2]] / (2 * tile)) * 2 * tile   # tiles fixed in the world, around the root
            xy = base[:, None, :] + quad[None] + o
            floor.set_verts(np.concatenate([xy, np.zeros(xy.shape[:2] + (1,))], axis=2))
            trail.set_data_3d(data[:k + 1, 0, 0], data[:k + 1, 0, 2], np.zeros(k + 1))
            for line, ch in zip(lines, chains):
                line.set_data_3d(p[ch, 0], p[ch, 2], p[ch, 1])
            pts.set_data_3d(p[:, 0], p[:, 2], p[:, 1])
            yield _canvas_rgb(fig)
    finally:
        plt.close(fig)


def _chains(parents):
    """Kinematic chains (lists of joint indices) from a parents array, like MDM's kinematic_tree."""
    children = {}
    for j, p in enumerate(parents):
        children.setdefault(int(p), []).append(j)
    chains = []

    def walk(j, chain):
        kids = children.get(j, [])
        if not kids:
            chains.append(chain)
            return
        for i, c in enumerate(kids):
            walk(c, chain + [c] if i == 0 else [j, c])

    for root in children.get(-1, []):
        walk(root, [root])
    return chains


# --------------------------------------------------------------------------------------------------
def load_clip(path: Path, frames: int):
    import numpy as np

    sys.path.insert(0, str(REPO))
    if path.is_file():
        from flowcore.commands.render import load_motion_checked, motion_to_character

        m = load_motion_checked(str(path))
        ch = motion_to_character(m, label=path.name)
        src = str(path)
    else:
        from renderer.synthetic import walking_character

        ch = walking_character(n_frames=frames)
        src = f"synthetic walk (clip {path} not found)"
    if ch.n_frames < frames:
        reps = -(-frames // ch.n_frames)
        ch.positions = np.concatenate([ch.positions] * reps)[:frames]
    ch.positions = ch.positions[:frames]
    if ch.contacts is not None:
        ch.contacts = np.resize(ch.contacts, (frames, ch.contacts.shape[1]))
    return ch, src


def flowreel_variant(ch, size: int, ffmpeg: str, **settings) -> dict:
    """render only: FrameStream frames to arrays; render+encode: renderer.render_video (the real
    API: scene preparation, streaming into ffmpeg, atomic MP4); encode only: the pre-rendered
    frames piped into the same ffmpeg command."""
    from renderer import FrameStream, RenderSettings, Scene, render_video

    s = RenderSettings(width=size, height=size, **settings)
    fs = FrameStream(Scene([ch]), s)
    fs.frame(0)
    t0 = time.perf_counter()
    c0 = time.process_time()
    frames = [fs.frame(k) for k in range(fs.n_frames)]
    render_s = time.perf_counter() - t0
    render_cpu = time.process_time() - c0
    n = len(frames)
    enc_only, _, _, enc_cpu = _timed_encode(iter(frames), ffmpeg, size, size, fs.fps, s.preset)
    del frames
    fs.close()
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        res = render_video(Scene([ch]), s, Path(d) / "bench.mp4")
        enc_s = time.perf_counter() - t0
    return {"render_fps": n / render_s, "render_encode_fps": n / enc_s, "encode_only_fps": n / enc_only,
            "render_cpu_ms": 1e3 * render_cpu / n, "encode_cpu_ms": 1e3 * enc_cpu / n,
            "render_ms_per_frame": 1e3 * render_s / n, "encode_ms_per_frame": 1e3 * enc_only / n, "frames": n,
            "encode_wait_s": res.encode_wait_s, "settings": {k: v for k, v in settings.items()}}


def mpl_variant(gen, P, parents, size: int, ffmpeg: str, fps: float) -> dict:
    t0 = time.perf_counter()
    c0 = time.process_time()
    frames = list(gen(P, parents, size))
    render_s = time.perf_counter() - t0
    render_cpu = time.process_time() - c0
    h, w = frames[0].shape[:2]
    n = len(frames)
    enc_only, _, _, enc_cpu = _timed_encode(iter(frames), ffmpeg, w, h, fps)
    del frames
    enc_s, n, _, _ = _timed_encode(gen(P, parents, size), ffmpeg, w, h, fps)
    return {"render_fps": n / render_s, "render_encode_fps": n / enc_s, "encode_only_fps": n / enc_only,
            "render_cpu_ms": 1e3 * render_cpu / n, "encode_cpu_ms": 1e3 * enc_cpu / n,
            "render_ms_per_frame": 1e3 * render_s / n, "frames": n, "size": [w, h]}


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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clip", type=Path, default=DEFAULT_CLIP)
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--sizes", default="512,1024")
    ap.add_argument("--pyrender-python", default=str(Path(tempfile.gettempdir()) / "pyrender-venv" / "bin" / "python"),
                    help="python of a throwaway venv with `pip install pyrender 'numpy<2'` (skipped if missing)")
    ap.add_argument("--skip", default="", help="comma-separated variants to skip (mpl_mdm, mpl_best, pyrender)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--profile", action="store_true",
                    help="only print flowreel's CPU ms per frame per GL stage (Engine.profile) and exit")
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
    if args.profile:
        from renderer import FrameStream, RenderSettings, Scene

        for size in [int(s) for s in args.sizes.split(",")]:
            for aa in ("edge", "msaa"):
                with FrameStream(Scene([ch]), RenderSettings(width=size, height=size, aa=aa), text=False) as fs:
                    fs.engine.render(fs.draw_list(0))
                    fs.engine.profile = {}
                    for k in range(fs.n_frames):
                        fs.engine.render(fs.draw_list(k))
                    prof, fs.engine.profile = fs.engine.profile, None
                total = 1e3 * sum(prof.values()) / fs.n_frames
                stages = "  ".join(f"{k} {1e3 * v / fs.n_frames:.2f}" for k, v in prof.items())
                print(f"{size}x{size} aa={aa}: {total:.2f} ms/frame CPU | {stages}")
        return 0
    for size in [int(s) for s in args.sizes.split(",")]:
        res: dict = {}
        res["flowreel"] = flowreel_variant(ch, size, ffmpeg)                      # shadows, edge AA
        res["flowreel_msaa"] = flowreel_variant(ch, size, ffmpeg, aa="msaa")
        res["flowreel_no_shadows"] = flowreel_variant(ch, size, ffmpeg, shadows=False)
        res["flowreel_no_aa"] = flowreel_variant(ch, size, ffmpeg, aa="none")
        res["flowreel_ultrafast"] = flowreel_variant(ch, size, ffmpeg, preset="ultrafast")
        try:
            osm = get_backend("osmesa")
            res["flowreel_osmesa"] = flowreel_variant(ch, size, ffmpeg, platform="osmesa")
            del osm
        except Exception as exc:  # OSMesa missing: report, keep going
            res["flowreel_osmesa"] = {"error": str(exc)}
        if "mpl_mdm" not in skip:
            res["mpl_mdm"] = mpl_variant(mpl_mdm_frames, P, parents, size, ffmpeg, ch.fps)
        if "mpl_best" not in skip:
            res["mpl_best"] = mpl_variant(mpl_best_frames, P, parents, size, ffmpeg, ch.fps)
        if "pyrender" not in skip:
            if Path(args.pyrender_python).exists():
                res["pyrender"] = pyrender_variant(args.pyrender_python, ch, size, True, ffmpeg)
                res["pyrender_no_shadows"] = pyrender_variant(args.pyrender_python, ch, size, False, ffmpeg)
            else:
                res["pyrender"] = {"error": f"skipped: {args.pyrender_python} not found (python -m venv "
                                            f"/tmp/pyrender-venv && /tmp/pyrender-venv/bin/pip install pyrender 'numpy<2')"}
        results["sizes"][size] = res
        _print_table(size, res)
    results["load_after"] = os.getloadavg()
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=1))
        print(f"wrote {args.json}")
    return 0


def _print_table(size: int, res: dict) -> None:
    best = res.get("mpl_best", {})
    print(f"\n{size}x{size}: wall fps (render only | render+encode); CPU ms per frame (render + encode);"
          f" speed-up over mpl_best in wall fps (render+encode) and in CPU per frame")
    for name, r in res.items():
        if "error" in r:
            print(f"  {name:20s} {r['error']}")
            continue
        wall = cpu = ""
        if best.get("render_encode_fps"):
            wall = f"x{r['render_encode_fps'] / best['render_encode_fps']:.1f}"
            cpu = f"x{(best['render_cpu_ms'] + best['encode_cpu_ms']) / (r['render_cpu_ms'] + r['encode_cpu_ms']):.1f}"
        print(f"  {name:20s} {r['render_fps']:7.1f} | {r['render_encode_fps']:7.1f}   cpu {r['render_cpu_ms']:6.1f}"
              f" + {r['encode_cpu_ms']:5.1f} ms   {wall:>6s} {cpu:>6s}")


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--pyrender-worker":
        npz, size, shadows, ff = sys.argv[2], int(sys.argv[3]), bool(int(sys.argv[4])), sys.argv[5]
        print(json.dumps(pyrender_worker(npz, size, shadows, ff)))
        sys.exit(0)
    sys.exit(main())
