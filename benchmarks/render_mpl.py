"""The matplotlib baselines of benchmarks/render.py: MDM's `plot_3d_motion` ported line by line
(rebuilding the 3D axes every frame, saved through FuncAnimation), and the best case (artists made
once, updated per frame). Each yields uint8 RGB frames [size, size, 3] of joint positions P
[T, J, 3] (cm, Y up) with `parents` [J].
"""

from __future__ import annotations

import os
import tempfile

MPL_X264 = ["-preset", "veryfast", "-crf", "20"]   # the matplotlib variants' encoder settings (unchanged)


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


def _mdm_plot(P, parents, size):
    """MDM's `plot_3d_motion` (motion-diffusion-model, data_loaders/humanml/utils/plot_script.py),
    ported line by line to matplotlib 3.x. Returns (fig, update, n_frames); `update(index)` is MDM's
    per-frame function. What it does, per frame:
      * removes every line and collection of the 3D axes (MDM: `ax.lines = []; ax.collections = []`,
        read-only properties since matplotlib 3.5, so each artist is removed), i.e. the axes content
        is rebuilt from nothing every frame;
      * resets the view (elev 120, azim -90) and the axis limits;
      * builds a new floor polygon (Poly3DCollection, grey, alpha 0.5) spanning the clip's x/z
        extent, moved under the root of this frame (the skeleton stays centred, the floor slides);
      * draws the root trajectory so far (as in the HumanML3D / T2M version of the function);
      * draws each kinematic chain as one thick `plot3D` line in per-chain colours (first 5 chains
        4 px, others 2 px); axis off, no tick labels; a suptitle (the prompt, wrapped at 20 chars).
    MDM then saves through `FuncAnimation(...).save(path, fps=fps)` (matplotlib's FFMpegWriter:
    `savefig(format='rgba')` of the whole figure per frame into ffmpeg's stdin). Differences, none of
    which makes it faster than the original: `computed_zorder=False` (matplotlib >= 3.5 would draw the
    floor over the skeleton otherwise), figure size = the benchmark size (MDM: 3 x 3 inches), x264
    `-preset veryfast -crf 20` (MDM: matplotlib's default, x264's slower `medium` preset), and
    `ax.dist = 7.5` is left out (deprecated since matplotlib 3.6; it only zooms)."""
    from textwrap import wrap

    import numpy as np
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    plt, fig, ax = _mpl_figure(size)
    title = "\n".join(wrap("a person walks forward at a normal pace", 20))
    radius = 3.0
    # init()
    ax.set_xlim3d([-radius / 2, radius / 2])
    ax.set_ylim3d([0, radius])
    ax.set_zlim3d([-radius / 3.0, radius * 2 / 3.0])
    fig.suptitle(title, fontsize=10)
    ax.grid(False)
    data = P.copy() / 100.0 * 1.3  # MDM scales HumanML3D positions (metres) by 1.3
    mins, maxs = data.min(axis=(0, 1)), data.max(axis=(0, 1))
    height_offset = mins[1]
    data[:, :, 1] -= height_offset
    traj = data[:, 0, [0, 2]]
    data[..., 0] -= data[:, 0:1, 0]
    data[..., 2] -= data[:, 0:1, 2]
    chains = _chains(parents)
    colors = ["#DD5A37", "#D69E00", "#B75A39", "#FF6D00", "#DDB50E"]

    def plot_xz_plane(minx, maxx, miny, minz, maxz):
        verts = [[minx, miny, minz], [minx, miny, maxz], [maxx, miny, maxz], [maxx, miny, minz]]
        xz_plane = Poly3DCollection([verts])
        xz_plane.set_facecolor((0.5, 0.5, 0.5, 0.5))
        ax.add_collection3d(xz_plane)

    def update(index):
        for artist in list(ax.lines) + list(ax.collections):   # MDM: ax.lines = []; ax.collections = []
            artist.remove()
        ax.view_init(elev=120, azim=-90)
        ax.set_xlim3d([-radius / 2, radius / 2])
        ax.set_ylim3d([0, radius])
        ax.set_zlim3d([-radius / 3.0, radius * 2 / 3.0])
        plot_xz_plane(mins[0] - traj[index, 0], maxs[0] - traj[index, 0], 0, mins[2] - traj[index, 1],
                      maxs[2] - traj[index, 1])
        if index > 1:
            ax.plot3D(traj[:index, 0] - traj[index, 0], np.zeros_like(traj[:index, 0]),
                      traj[:index, 1] - traj[index, 1], linewidth=1.0, color="blue")
        for i, (chain, color) in enumerate(zip(chains, colors * 4)):
            linewidth = 4.0 if i < 5 else 2.0
            ax.plot3D(data[index, chain, 0], data[index, chain, 1], data[index, chain, 2], linewidth=linewidth,
                      color=color)
        plt.axis("off")
        ax.set_xticklabels([])
        ax.set_yticklabels([])
        ax.set_zticklabels([])

    return plt, fig, update, P.shape[0]


def mpl_mdm_frames(P, parents, size):
    """MDM's per-frame work and frame grab: update(index), then what FFMpegWriter.grab_frame does
    (`fig.savefig(sink, format='rgba', dpi=fig.dpi)`), here into memory; yields RGB arrays."""
    import io

    import numpy as np

    plt, fig, update, n = _mdm_plot(P, parents, size)
    w, h = (int(round(v)) for v in fig.get_size_inches() * fig.dpi)
    buf = io.BytesIO()
    try:
        for index in range(n):
            update(index)
            buf.seek(0)
            buf.truncate()
            fig.savefig(buf, format="rgba", dpi=fig.dpi)
            yield np.frombuffer(buf.getbuffer(), dtype=np.uint8).reshape(h, w, 4)[..., :3].copy()
    finally:
        plt.close(fig)


def mpl_mdm_save(P, parents, size, ffmpeg: str, fps: float, x264: list[str] | None = None) -> int:
    """MDM's own render+encode: FuncAnimation(fig, update, ...).save() through matplotlib's
    FFMpegWriter with the benchmark's ffmpeg and the matplotlib variants' x264 settings (x264=[]:
    matplotlib's defaults, i.e. x264's `medium` preset at CRF 23, as MDM itself runs). Note that
    FuncAnimation draws each frame twice: canvas.draw_idle() after update(), then savefig() in
    grab_frame. Returns the frames written (the caller times it)."""
    import matplotlib as mpl
    from matplotlib.animation import FFMpegWriter, FuncAnimation

    mpl.rcParams["animation.ffmpeg_path"] = ffmpeg
    fd, out = tempfile.mkstemp(suffix=".mp4")
    os.close(fd)
    plt, fig, update, n = _mdm_plot(P, parents, size)
    try:
        ani = FuncAnimation(fig, update, frames=n, interval=1000 / fps, repeat=False)
        args = (MPL_X264 if x264 is None else x264) + ["-movflags", "+faststart"]
        ani.save(out, writer=FFMpegWriter(fps=fps, codec="libx264", extra_args=args))
    finally:
        plt.close(fig)
        os.unlink(out)
    return n


def mpl_mdm_draw_frames(P, parents, size):
    """The previous MDM-style variant: MDM's update(index), then `fig.canvas.draw()` and the Agg
    buffer instead of savefig (the cheapest way to get the same pixels out of matplotlib)."""
    plt, fig, update, n = _mdm_plot(P, parents, size)
    try:
        for index in range(n):
            update(index)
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
