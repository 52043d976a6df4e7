"""Filmstrip stills as in paper figures: several poses of one motion in one image, placed along the
trajectory (or time-shifted when the motion stays in place), colour graded from light (early) to
full colour (late); PNG from the GL renderer and a vector PDF (stick figures as lines and discs,
painter-sorted, drawn with matplotlib) or, for mannequins/meshes, the PNG embedded in a PDF.
"""

from __future__ import annotations

import colorsys
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from renderer.camera import view_direction
from renderer.encode import finalize, save_png, tmp_beside
from renderer.errors import RenderInputError
from renderer.frames import FrameStream
from renderer.scene import PALETTE, Character, Scene, figure_height
from renderer.settings import MAX_SIDE, RGB, RenderSettings
from renderer.text import get_font


@dataclass
class FilmstripResult:
    png: Path
    pdf: Path | None
    frames: list[int]              # source frame index of each pose
    times: list[float]             # seconds
    width: int
    height: int
    time_shifted: bool
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"png": str(self.png), "pdf": None if self.pdf is None else str(self.pdf), "frames": self.frames,
                "times": self.times, "width": self.width, "height": self.height, "time_shifted": self.time_shifted,
                "notes": self.notes}


def graded_colors(base: RGB, n: int, light: float = 0.80, dark: float | None = None) -> list[RGB]:
    """n colours from a pale tint of `base` (early) to `base` itself (late)."""
    h, l, s = colorsys.rgb_to_hls(*base)
    dark = l if dark is None else dark
    out = []
    for i in range(n):
        w = i / max(1, n - 1)
        li = light + (dark - light) * w
        si = s * (0.45 + 0.55 * w)
        out.append(tuple(float(np.clip(v, 0, 1)) for v in colorsys.hls_to_rgb(h, li, si)))
    return out  # type: ignore[return-value]


def _facing(pos: np.ndarray, sides: np.ndarray) -> np.ndarray | None:
    """Mean facing direction (xz, unit) from the left-right axis: facing = left x up."""
    if not ((sides == "L").any() and (sides == "R").any()):
        return None
    lr = pos[:, sides == "L"].mean(axis=1) - pos[:, sides == "R"].mean(axis=1)
    f = np.cross(lr, np.array([0.0, 1.0, 0.0])).mean(axis=0)
    f[1] = 0.0
    n = np.linalg.norm(f)
    return f / n if n > 1e-6 else None


def render_filmstrip(character: Character, settings: RenderSettings | None, path: str | Path,
                     n_poses: int = 7, pdf: str | Path | None = None, frames: Sequence[int] | None = None,
                     time_shift: bool | str = "auto", projection: str = "orthographic",
                     color: RGB | None = None, time_labels: bool = True, azimuth_deg: float | None = None
                     ) -> FilmstripResult:
    """Render `n_poses` poses of `character` into one PNG (`path`) and optionally a PDF.

    Poses are evenly spaced over the clip (or at `frames`). Travelling motions are seen from the
    side of their main travel direction; motions that stay in place (root travel < half the
    figure height, with time_shift="auto") are shifted sideways so the poses do not overlap,
    as the paper does for visualisation. The image height is settings.height; the width follows
    the poses' extent.
    """
    s = settings or RenderSettings()
    s, notes = s.checked()
    T = character.n_frames
    if frames is None:
        if n_poses < 1:
            raise RenderInputError("n_poses must be >= 1")
        lo, hi = (s.frame_range if s.frame_range else (0, T))
        hi = min(hi, T)
        frames = [int(round(v)) for v in np.linspace(lo, hi - 1, min(n_poses, hi - lo))]
    frames = [int(f) for f in frames]
    if any(not 0 <= f < T for f in frames):
        raise RenderInputError(f"filmstrip frames must be within 0..{T - 1}, got {frames}")
    pos = character.positions
    h = figure_height(pos)
    sides = character.side_labels()
    root = pos[:, int(np.nonzero(np.asarray(character.parents) < 0)[0][0])]
    travel = root[frames[-1], [0, 2]] - root[frames[0], [0, 2]]
    extent = float(np.ptp(root[frames][:, [0, 2]], axis=0).max()) if len(frames) > 1 else 0.0
    shifted = bool(time_shift is True or (time_shift == "auto" and extent < 0.5 * h and len(frames) > 1))

    facing = _facing(pos[frames], sides)
    if azimuth_deg is not None:
        az = float(azimuth_deg)
    elif shifted or np.linalg.norm(travel) < 1e-6:
        # spread along the axis perpendicular to the view; look at the figure's front if known
        f = facing if facing is not None else np.array([0.0, 0.0, 1.0])
        az = math.degrees(math.atan2(f[0], f[2]))
    else:
        # camera on the side that makes the travel direction the image's +x: time runs left to right
        d = travel / np.linalg.norm(travel)
        back_xz = np.array([-d[1], d[0]])          # (x, z) of up x travel... = travel x up
        az = math.degrees(math.atan2(back_xz[0], back_xz[1]))
    back = view_direction(az, s.elevation_deg)
    right = np.cross(-back, np.array([0.0, 1.0, 0.0]))
    right /= np.linalg.norm(right)

    offsets = np.zeros((len(frames), 3))
    if shifted:
        rel = pos[frames] - root[frames][:, None, :]
        width = float(np.abs(rel @ right).max()) * 2.0
        spacing = width + 0.18 * h
        offsets = np.arange(len(frames))[:, None] * spacing * right[None, :]
        offsets -= root[frames] * np.array([1, 0, 1]) - root[frames[0]] * np.array([1, 0, 1])  # stack in place
    base = color or character.color or PALETTE[0]
    cols = graded_colors(base, len(frames))
    poses = []
    for i, f in enumerate(frames):
        poses.append(Character(
            positions=pos[f:f + 1] + offsets[i], parents=character.parents, fps=character.fps,
            joint_names=character.joint_names, color=cols[i],
            left=character.left, right=character.right, sides=character.sides,
            rotations=None if character.rotations is None else character.rotations[f:f + 1],
            rest_positions=character.rest_positions, style=character.style, mesh=character.mesh,
            label=""))
    # Size: height fixed, width from the projected extent of all poses.
    allp = np.concatenate([p.positions[0] for p in poses])
    up = np.cross(right, -back)
    xr = float(np.ptp(allp @ right)) + 0.3 * h
    yr = float(np.ptp(allp @ up)) + 0.3 * h
    H = s.height
    W = int(min(MAX_SIDE, max(H * 0.6, H * xr / max(yr, 1e-6))) // 2 * 2)
    fs_settings = s.replace(width=W, height=H, camera="fixed", projection=projection, azimuth_deg=az, trail=False,
                            contact_markers=False, show_frame_counter=False, show_labels=False, fps=None,
                            frame_range=None, speed=1.0, margin=1.06)
    scene = Scene(poses, caption=s.caption)
    with FrameStream(scene, fs_settings) as fs:
        img = fs.frame(0)
        cam = fs.cameras[0]
        prep = fs.prepared
        times = [f / character.fps for f in frames]
        if time_labels:
            img = _time_labels(img, cam, [p.positions[0] for p in prep.characters], prep.floor_y, times, W, H)
        png = save_png(path, img)
        pdf_path = None
        if pdf is not None:
            pdf_path = Path(pdf)
            if character.style == "stick":
                _vector_pdf(pdf_path, fs, times if time_labels else None)
            else:
                _raster_pdf(pdf_path, img)
                notes.append("PDF embeds the raster image (vector output is for stick figures)")
    return FilmstripResult(png=png, pdf=pdf_path, frames=frames, times=[round(t, 4) for t in times], width=W,
                           height=H, time_shifted=shifted, notes=notes + fs.notes)


def _time_labels(img: np.ndarray, cam: object, poses: list[np.ndarray], floor_y: float, times: list[float],
                 W: int, H: int) -> np.ndarray:
    from PIL import Image, ImageDraw

    im = Image.fromarray(img)
    d = ImageDraw.Draw(im)
    font = get_font(max(10, int(H * 0.028)))
    for p, t in zip(poses, times):
        foot = p.mean(axis=0)
        foot[1] = floor_y
        px, _ = cam.project(foot[None, :], W, H)  # type: ignore[attr-defined]
        x, y = float(px[0, 0]), float(px[0, 1])
        text = f"{t:.1f} s"
        tw = font.getlength(text)
        y = min(y + 0.03 * H, H - font.size - 4)
        d.text((x - tw / 2, y), text, font=font, fill=(70, 72, 78))
    return np.asarray(im)


def _atomic_savefig(fig: object, path: Path) -> None:
    tmp = tmp_beside(path, ".pdf")
    try:
        fig.savefig(tmp, format="pdf")  # type: ignore[attr-defined]
        finalize(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _raster_pdf(path: Path, img: np.ndarray) -> None:
    from matplotlib.figure import Figure

    H, W = img.shape[:2]
    fig = Figure(figsize=(W / 100, H / 100), dpi=100)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.imshow(img, interpolation="lanczos")
    ax.set_axis_off()
    _atomic_savefig(fig, path)


def _vector_pdf(path: Path, fs: FrameStream, times: list[float] | None) -> None:
    """Stick figures as vector strokes: floor tiles, soft projected shadows, bones (round caps) and
    joints sorted far-to-near, all projected with the same camera as the PNG."""
    from matplotlib.collections import PolyCollection
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle

    s, prep, cam = fs.settings, fs.prepared, fs.cameras[0]
    W, H = fs.width, fs.height
    fig = Figure(figsize=(W / 100, H / 100), dpi=100)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_xlim(0, W)
    ax.set_ylim(H, 0)
    ax.set_axis_off()
    fig.patch.set_facecolor(s.background)
    ax.set_facecolor(s.background)
    px_per_cm = H / cam.ortho_height if cam.projection == "orthographic" else H / (
        2 * np.linalg.norm(cam.eye - cam.target) * math.tan(math.radians(cam.fov_deg) / 2))
    pt_per_px = 72.0 / 100.0
    allp = np.concatenate([pc.positions[0] for pc in prep.characters])
    tile = s.checker_size or max(10.0, 0.3 * prep.height)
    if s.floor:
        x0, x1 = allp[:, 0].min() - 2 * prep.height, allp[:, 0].max() + 2 * prep.height
        z0, z1 = allp[:, 2].min() - 2 * prep.height, allp[:, 2].max() + 2 * prep.height
        xs = np.arange(math.floor(x0 / tile), math.ceil(x1 / tile)) * tile
        zs = np.arange(math.floor(z0 / tile), math.ceil(z1 / tile)) * tile
        polys, fcols = [], []
        for xi in xs:
            for zi in zs:
                q = np.array([[xi, prep.floor_y, zi], [xi + tile, prep.floor_y, zi],
                              [xi + tile, prep.floor_y, zi + tile], [xi, prep.floor_y, zi + tile]])
                pp, dep = cam.project(q, W, H)
                if (dep <= 0).any():
                    continue
                polys.append(pp)
                fcols.append(s.floor_colors[int(round(xi / tile + zi / tile)) % 2])
        ax.add_collection(PolyCollection(polys, facecolors=fcols, edgecolors="none", zorder=0,
                                         antialiased=False))
    la, le = math.radians(s.light_azimuth_deg), math.radians(s.light_elevation_deg)
    L = np.array([math.sin(la) * math.cos(le), math.sin(le), math.cos(la) * math.cos(le)])
    items = []   # (depth, kind, payload)
    for pc in prep.characters:
        p = pc.positions[0]
        par = pc.parents
        shadow = p - ((p[:, 1] - prep.floor_y) / L[1])[:, None] * L
        sp, _ = cam.project(shadow, W, H)
        jp, jd = cam.project(p, W, H)
        lw = max(0.5, 2 * pc.bone_radius * px_per_cm * pt_per_px)
        for j, q in enumerate(par):
            if q < 0:
                continue
            ax.plot(sp[[q, j], 0], sp[[q, j], 1], color=(0, 0, 0), alpha=0.12, lw=lw * 1.3,
                    solid_capstyle="round", zorder=1)
            col = tuple(pc.joint_colors[j])
            items.append((0.5 * (jd[q] + jd[j]), "bone", (jp[[q, j]], col, lw)))
        for j in range(len(par)):
            items.append((jd[j] - 1e-3, "joint", (jp[j], tuple(pc.joint_colors[j]), pc.joint_radius * px_per_cm)))
    items.sort(key=lambda it: -it[0])
    for z, (depth, kind, payload) in enumerate(items):
        if kind == "bone":
            xy, col, lw = payload
            ax.plot(xy[:, 0], xy[:, 1], color=col, lw=lw, solid_capstyle="round", zorder=2 + z * 1e-4)
        else:
            c, col, r = payload
            ax.add_patch(Circle((c[0], c[1]), r, facecolor=col, edgecolor="none", zorder=2 + z * 1e-4))
    if times:
        for pc, t in zip(prep.characters, times):
            foot = pc.positions[0].mean(axis=0)
            foot[1] = prep.floor_y
            fp, _ = cam.project(foot[None, :], W, H)
            ax.text(fp[0, 0], min(fp[0, 1] + 0.03 * H + 0.014 * H, H - 0.02 * H), f"{t:.1f} s", ha="center",
                    va="center", fontsize=max(6, 0.028 * H * pt_per_px), color=(0.27, 0.28, 0.3), zorder=5)
    if s.caption:
        ax.text(0.012 * W, 0.02 * H, s.caption, ha="left", va="top", fontsize=max(6, 0.032 * H * pt_per_px),
                color=(0.08, 0.09, 0.11), zorder=6,
                bbox=dict(boxstyle="round,pad=0.3", fc=(1, 1, 1, 0.72), ec="none"))
    _atomic_savefig(fig, path)
