"""HTML pages and plots for a job: the index, comparison grids, user-study survey/results pages.

Why a module of its own: pages are the product a user opens first, and they must work from
`file://` with no network (all assets are local files copied next to the page; a
Content-Security-Policy meta tag forbids remote loads), show user text safely (Jinja2 autoescape;
data for scripts goes through `|tojson` into `<script type="application/json">`), and keep the
videos of a row in sync (renderer/templates/assets/report.js).

The renderer never imports flowcore: callers hand over plain data (dataclasses below, strings,
numbers) and plain arrays (positions [T, J, 3] in cm, Y up; contacts [T, 4] bool in the order
L heel, L toe, R heel, R toe; fps in frames per second).

3D viewer: a Clip with `motion3d` (positions, parents, fps) gets a "3D" button on its cell that
opens an orbit/scrub WebGL2 view of its joints (renderer/templates/assets/viewer.js), synced with
the row's videos. The joints are written as a small script file per clip, `<page stem>.motion/<hash>.js`
beside the page, assigning `window.FLOWREEL_MOTIONS[hash]` (a <script>, because Chromium blocks
fetch/XHR from file:// pages); the file holds numbers only, no user text.
"""

from __future__ import annotations

import contextlib
import difflib
import hashlib
import json
import os
import re
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import jinja2
import numpy as np

from renderer.errors import RenderInputError

#: The Jinja page templates and their assets (package data: they ship in the wheel).
TEMPLATE_DIR = Path(__file__).resolve().parent / "templates"
ASSET_DIR = TEMPLATE_DIR / "assets"

#: No remote loads: everything comes from the page's own folder (file://), data: or blob: URLs.
CSP = ("default-src 'none'; script-src 'self'; style-src 'self' 'unsafe-inline'; "
       "img-src 'self' data: blob:; media-src 'self' data: blob:; font-src 'self' data:; "
       "connect-src 'none'; object-src 'none'; base-uri 'none'; form-action 'none'")

CONTACT_NAMES = ("L heel", "L toe", "R heel", "R toe")
PLOT_COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf", "#8c564b", "#e377c2")


# --------------------------------------------------------------------------------------------------
# Page data (plain values; paths are relative to the page)
# --------------------------------------------------------------------------------------------------

@dataclass
class Motion3D:
    """A clip's joints for the page's 3D viewer: positions [T, J, 3] in cm in the world frame (Y up,
    the floor at y = 0, never moved), parents [J] (-1 for roots), the motion's fps. Optional joint
    names give left/right colours and the mannequin's proportions (renderer.mannequin.body_part);
    `color` is an sRGB triple (0-1) or '#rrggbb' (default: the renderer's first palette colour)."""

    positions: Any
    parents: Sequence[int]
    fps: float
    joint_names: Sequence[str] | None = None
    color: tuple[float, float, float] | str | None = None


@dataclass
class Clip:
    """One cell of a comparison grid: a video with its context."""

    label: str
    video: str | None = None  # relative URL of an MP4/WebM
    poster: str | None = None
    filmstrip: str | None = None
    fps: float = 30.0
    frames: int = 0  # number of video frames (0: unknown, taken from the video's duration)
    prompt: str | None = None  # the text the clip was made from (target prompt for edits)
    source_prompt: str | None = None  # for edits: the source text (the page highlights the diff)
    kind: str = ""
    params: Mapping[str, Any] = field(default_factory=dict)
    metrics: Mapping[str, Any] = field(default_factory=dict)
    links: Mapping[str, str] = field(default_factory=dict)  # e.g. {"BVH": "../tasks/x/motion.bvh"}
    note: str | None = None  # e.g. "failed: ..." shown in place of the video
    warnings: list[str] = field(default_factory=list)  # shown prominently on the cell (e.g. feet off the floor)
    motion3d: Motion3D | None = None  # joints for the cell's 3D viewer (None: no viewer button)


@dataclass
class Plot:
    title: str
    src: str  # relative URL of a PNG
    alt: str = ""


@dataclass
class Row:
    label: str
    clips: list[Clip | None]
    plots: list[Plot] = field(default_factory=list)
    start: int = 0  # the frame the row's scrubber, counter and videos start at (the posters' frame)


@dataclass
class ComparisonPage:
    title: str
    columns: list[str]
    rows: list[Row]
    description: str | None = None
    job_title: str = ""
    index_href: str = "index.html"
    shared_camera: bool = False  # the rows' videos share one camera distance and height (says so on the page)


@dataclass
class IndexTask:
    id: str
    kind: str
    label: str = ""
    method: str = ""
    prompt: str | None = None
    status: str = ""  # e.g. "done", "cached", "failed: ..."
    poster: str | None = None
    links: Mapping[str, str] = field(default_factory=dict)
    seconds: float | None = None  # run time
    warnings: list[str] = field(default_factory=list)
    backend: str | None = None  # which renderer drew its clip: "raster", "egl", "osmesa"


@dataclass
class IndexLink:
    title: str
    href: str
    note: str = ""


@dataclass
class IndexPage:
    title: str
    description: str | None = None
    comparisons: list[IndexLink] = field(default_factory=list)
    studies: list[IndexLink] = field(default_factory=list)
    tasks: list[IndexTask] = field(default_factory=list)
    info: Mapping[str, Any] = field(default_factory=dict)  # run facts: versions, date, timings
    manifest_href: str | None = "run.json"

    @property
    def backends(self) -> list[tuple[str, list[str]]]:
        """(backend, ids of the tasks whose clip it drew), for the footer; tasks without a clip left out."""
        out: dict[str, list[str]] = {}
        for t in self.tasks:
            if t.backend:
                out.setdefault(t.backend, []).append(t.id)
        return sorted(out.items())


# --------------------------------------------------------------------------------------------------
# Jinja environment, assets, atomic writes
# --------------------------------------------------------------------------------------------------

def make_environment(template_dir: str | Path | None = None) -> jinja2.Environment:
    """Jinja2 environment over `template_dir` (default `TEMPLATE_DIR`, renderer/templates/) with
    autoescape on for every template (HTML only).

    StrictUndefined: a misspelt variable fails loudly instead of rendering as nothing.
    """
    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(template_dir or TEMPLATE_DIR)),
        autoescape=True,
        undefined=jinja2.StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
        keep_trailing_newline=True,
    )
    env.globals["CSP"] = CSP
    env.filters["fmt"] = format_value
    return env


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    """Temp file in the same folder + os.replace; the file gets the usual 0666 & ~umask mode
    (mkstemp would leave it private, 0600, which breaks sharing a page folder)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write UTF-8 text via a temp file + os.replace, so readers never see half a file."""
    _atomic_write_bytes(Path(path), text.encode("utf-8"))


def render_template(name: str, context: Mapping[str, Any], path: str | Path,
                    env: jinja2.Environment | None = None) -> Path:
    """Render `TEMPLATE_DIR/<name>` with `context` to `path` (atomic)."""
    env = env or make_environment()
    html = env.get_template(name).render(**context)
    write_text_atomic(path, html)
    return Path(path)


def copy_assets(dest_dir: str | Path, names: Iterable[str] = ("report.css", "report.js", "viewer.js")) -> list[Path]:
    """Copy page assets from TEMPLATE_DIR/assets/ into `dest_dir` (atomic per file); returns the copies."""
    dest = Path(dest_dir)
    out = []
    for name in names:
        src = ASSET_DIR / name
        if not src.is_file():
            raise RenderInputError(f"missing page asset {src}")
        target = dest / name
        _atomic_write_bytes(target, src.read_bytes())
        out.append(target)
    return out


def relpath(target: str | Path, start_dir: str | Path) -> str:
    """A URL-style relative path from a page's folder to a file (forward slashes)."""
    return Path(os.path.relpath(Path(target), Path(start_dir))).as_posix()


def format_value(v: Any) -> str:
    """Compact display of a parameter/metric value: 3 significant decimals for floats."""
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if not np.isfinite(v):
            return str(v)
        if v != 0 and (abs(v) < 1e-3 or abs(v) >= 1e5):
            return f"{v:.3g}"
        return f"{v:.4g}"
    if isinstance(v, (list, tuple)):
        return ", ".join(format_value(x) for x in v)
    return "" if v is None else str(v)


# --------------------------------------------------------------------------------------------------
# Prompt diff
# --------------------------------------------------------------------------------------------------

_TOKEN_RE = re.compile(r"\s+|[^\s]+")


def prompt_diff(source: str, target: str) -> list[tuple[str, str]]:
    """Word-level diff of two prompts as (op, text) segments, op in {"same", "del", "ins"}.

    Whitespace is kept so that joining the "same" and "ins" texts gives back `target` exactly and
    "same" + "del" gives back `source`. Words compare case-insensitively, ignoring trailing
    punctuation (so "forward." equals "forward").
    """
    a = _TOKEN_RE.findall(source)
    b = _TOKEN_RE.findall(target)

    def norm(tok: str) -> str:
        return " " if tok.isspace() else tok.lower().strip(".,;:!?\"'")

    sm = difflib.SequenceMatcher(a=[norm(t) for t in a], b=[norm(t) for t in b], autojunk=False)
    out: list[tuple[str, str]] = []

    def add(op: str, text: str) -> None:
        if not text:
            return
        if out and out[-1][0] == op:
            out[-1] = (op, out[-1][1] + text)
        else:
            out.append((op, text))

    for tag, i1, i2, j1, j2 in sm.get_opcodes():
        if tag == "equal":
            add("same", "".join(b[j1:j2]))
        else:
            if i2 > i1:
                add("del", "".join(a[i1:i2]))
            if j2 > j1:
                add("ins", "".join(b[j1:j2]))
    return out


# --------------------------------------------------------------------------------------------------
# Plots (matplotlib, no pyplot: no global state, no display needed)
# --------------------------------------------------------------------------------------------------

def _figure(w_in: float, h_in: float):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w_in, h_in), dpi=110, layout="constrained")
    return fig


def _save_png(fig, path: str | Path) -> Path:
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    _atomic_write_bytes(Path(path), buf.getvalue())
    return Path(path)


def _check_positions(name: str, p: np.ndarray) -> np.ndarray:
    p = np.asarray(p, dtype=np.float64)
    if p.ndim != 3 or p.shape[2] != 3 or p.shape[0] < 1:
        raise RenderInputError(f"{name}: positions must have shape [T, J, 3], got {p.shape}")
    if not np.isfinite(p).all():
        raise RenderInputError(f"{name}: positions contain NaN or infinite values")
    return p


def plot_foot_contacts(series: Sequence[tuple[str, np.ndarray, float]], path: str | Path) -> Path:
    """Foot-contact timeline: per clip four lanes (L heel, L toe, R heel, R toe), filled where the
    foot touches the ground. `series` = [(label, contacts [T, 4] bool, fps)]. Time axis in seconds."""
    n = max(1, len(series))
    fig = _figure(7.5, 0.35 + 0.9 * n)
    ax = fig.add_subplot()
    yticks, ylabels = [], []
    tmax = 0.0
    for i, (label, contacts, fps) in enumerate(series):
        c = np.asarray(contacts).astype(bool)
        if c.ndim != 2 or c.shape[1] != 4:
            raise RenderInputError(f"{label}: contacts must have shape [T, 4], got {c.shape}")
        if not fps > 0:
            raise RenderInputError(f"{label}: fps must be positive, got {fps}")
        tmax = max(tmax, len(c) / fps)
        base = (n - 1 - i) * 5.0
        for k in range(4):
            y = base + (3 - k)
            on = np.flatnonzero(np.diff(np.r_[0, c[:, k].astype(np.int8), 0]) == 1)
            off = np.flatnonzero(np.diff(np.r_[0, c[:, k].astype(np.int8), 0]) == -1)
            spans = [(s / fps, (e - s) / fps) for s, e in zip(on, off)]
            color = PLOT_COLORS[0] if k < 2 else PLOT_COLORS[1]
            ax.broken_barh(spans, (y - 0.38, 0.76), facecolors=color, alpha=0.85 if k % 2 == 0 else 0.55)
            yticks.append(y)
            ylabels.append(f"{label[:18]}  {CONTACT_NAMES[k]}" if k == 0 else CONTACT_NAMES[k])
    ax.set_yticks(yticks, ylabels, fontsize=7)
    ax.set_xlim(0, max(tmax, 1e-3))
    ax.set_ylim(-0.8, n * 5.0 - 1.2)
    ax.set_xlabel("time (s)")
    ax.set_title("Foot contacts (blue: left, red: right)", fontsize=9)
    ax.grid(axis="x", alpha=0.3)
    return _save_png(fig, path)


def plot_root_trajectory(series: Sequence[tuple[str, np.ndarray]], path: str | Path, root: int = 0) -> Path:
    """Root trajectory seen from above (X right, Z up the page), one line per clip, start marked by a
    circle and the end by a triangle. `series` = [(label, positions [T, J, 3] cm)]."""
    fig = _figure(4.6, 4.2)
    ax = fig.add_subplot()
    for i, (label, pos) in enumerate(series):
        p = _check_positions(label, pos)[:, root]
        color = PLOT_COLORS[i % len(PLOT_COLORS)]
        ax.plot(p[:, 0], p[:, 2], color=color, lw=1.6, label=label[:28])
        ax.plot(p[0, 0], p[0, 2], "o", color=color, ms=5)
        ax.plot(p[-1, 0], p[-1, 2], "^", color=color, ms=6)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (cm)")
    ax.set_ylabel("z (cm)")
    ax.set_title("Root trajectory from above (o start, ^ end)", fontsize=9)
    ax.grid(alpha=0.3)
    if series:
        ax.legend(fontsize=7, loc="best")
    return _save_png(fig, path)


def joint_speeds(positions: np.ndarray, fps: float) -> np.ndarray:
    """Per-frame joint speeds [T-1, J] in cm/s from positions [T, J, 3] cm."""
    p = _check_positions("positions", positions)
    if len(p) < 2:
        return np.zeros((0, p.shape[1]))
    return np.linalg.norm(np.diff(p, axis=0), axis=-1) * float(fps)


def plot_joint_speeds(series: Sequence[tuple[str, np.ndarray, float]], path: str | Path,
                      joints: Sequence[int] | None = None) -> Path:
    """Joint speed curves: mean speed over the (selected) joints vs time, one line per clip, with the
    fastest joint as a thin line. `series` = [(label, positions [T, J, 3] cm, fps)]."""
    fig = _figure(7.5, 2.8)
    ax = fig.add_subplot()
    for i, (label, pos, fps) in enumerate(series):
        s = joint_speeds(pos, fps)
        if joints is not None:
            s = s[:, list(joints)]
        if s.size == 0:
            continue
        t = (np.arange(len(s)) + 0.5) / fps
        color = PLOT_COLORS[i % len(PLOT_COLORS)]
        ax.plot(t, s.mean(axis=1), color=color, lw=1.6, label=f"{label[:28]} (mean)")
        ax.plot(t, s.max(axis=1), color=color, lw=0.7, alpha=0.5)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("speed (cm/s)")
    ax.set_title("Joint speed: mean over joints (thick), fastest joint (thin)", fontsize=9)
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    if series:
        ax.legend(fontsize=7, loc="upper right")
    return _save_png(fig, path)


def row_plots(out_dir: str | Path, page_dir: str | Path, name: str,
              clips: Sequence[tuple[str, np.ndarray, np.ndarray | None, float]],
              kinds: Sequence[str] = ("contacts", "trajectory", "speed")) -> list[Plot]:
    """Make the plots of one comparison row. `clips` = [(label, positions [T,J,3], contacts [T,4] or
    None, fps)]; returns Plot entries with paths relative to `page_dir`."""
    out_dir = Path(out_dir)
    plots: list[Plot] = []
    if not clips:
        return plots
    if "contacts" in kinds:
        with_c = [(l, c, f) for l, _, c, f in clips if c is not None]
        if with_c:
            p = plot_foot_contacts(with_c, out_dir / f"{name}-contacts.png")
            plots.append(Plot("Foot contacts", relpath(p, page_dir), "foot-contact timeline"))
    if "trajectory" in kinds:
        p = plot_root_trajectory([(l, pos) for l, pos, _, _ in clips], out_dir / f"{name}-trajectory.png")
        plots.append(Plot("Root trajectory", relpath(p, page_dir), "root trajectory seen from above"))
    if "speed" in kinds:
        p = plot_joint_speeds([(l, pos, f) for l, pos, _, f in clips], out_dir / f"{name}-speed.png")
        plots.append(Plot("Joint speed", relpath(p, page_dir), "joint speed curves"))
    return plots


# --------------------------------------------------------------------------------------------------
# Pages
# --------------------------------------------------------------------------------------------------

def _clip_context(c: Clip | None) -> dict | None:
    if c is None:
        return None
    diff = None
    if c.prompt is not None and c.source_prompt is not None and c.source_prompt != c.prompt:
        diff = prompt_diff(c.source_prompt, c.prompt)
    return {"c": c, "diff": diff}


def _table(rows: Sequence[Row], attr: str) -> list[tuple[str, list[list[str]]]]:
    """Per row: union of keys of `params`/`metrics` over its clips -> list of [key, v1, v2, ...]."""
    out = []
    for r in rows:
        keys: list[str] = []
        for c in r.clips:
            if c is not None:
                for k in getattr(c, attr):
                    if k not in keys:
                        keys.append(k)
        table = [[k] + [format_value(getattr(c, attr).get(k)) if c is not None else "" for c in r.clips]
                 for k in keys]
        out.append((r.label, table))
    return out


# --------------------------------------------------------------------------------------------------
# 3D viewer data (renderer/templates/assets/viewer.js)
# --------------------------------------------------------------------------------------------------

#: Bone radius per body part (renderer.mannequin.body_part of the bone's parent joint), as a share of
#: the figure height: a simple mannequin of tapered capsules. 0: not drawn (hair, sleeves, ...).
_PART_RADIUS = {"pelvis": 0.062, "spine": 0.056, "neck": 0.028, "head": 0.0, "clavicle": 0.026,
                "upper_arm": 0.026, "forearm": 0.021, "hand": 0.017, "finger": 0.0055, "thigh": 0.036,
                "shin": 0.028, "foot": 0.022, "toe": 0.017, "accessory": 0.0, "generic": 0.016}
_HEAD_RADIUS = 0.062  # x figure height
_MOTION_KEY_RE = re.compile(r"^[0-9a-f]{16}\.js$")


def _hex(rgb: Sequence[float]) -> str:
    return "#" + "".join(f"{int(round(float(np.clip(v, 0.0, 1.0)) * 255)):02x}" for v in rgb)


def motion_script(m: Motion3D) -> tuple[str, bytes, dict]:
    """The viewer's data file of one clip: (key, bytes of `window.FLOWREEL_MOTIONS[key] = {...}`,
    stats for the row's shared camera: y_lo, y_hi, reach, pad in cm).

    Positions are stored as integers in 0.1 cm (flat, frame-major); `centre` is the follow camera's
    target per frame (x, z in 0.1 cm: the joints' bounding-box centre smoothed over time like the
    renderer's follow camera). `radius[j]` is the bone parent(j) -> j, `joint_radius[j]` the sphere at
    j (cm; 0 = not drawn); `head` = [joint, radius, lift] (cm) for the mannequin's head. The key is the
    hash of the content, so the same motion on two rows is written once. Numbers only: no user text."""
    from renderer.camera import _gaussian_smooth
    from renderer.mannequin import body_part
    from renderer.scene import PALETTE, derive_side_colors, figure_height, side_from_name
    from renderer.settings import RenderSettings, parse_color

    p = _check_positions("motion3d", m.positions)
    T, J = p.shape[:2]
    parents = [int(x) for x in np.asarray(m.parents).reshape(-1)]
    if len(parents) != J or any(not -1 <= x < J or x == j for j, x in enumerate(parents)):
        raise RenderInputError(f"motion3d: parents must be {J} indices in -1 .. {J - 1} (not the joint itself)")
    fps = float(m.fps)
    if not (fps > 0 and np.isfinite(fps)):
        raise RenderInputError(f"motion3d: fps={m.fps}: expected a positive number")
    names = [str(n) for n in m.joint_names] if m.joint_names is not None else None
    if names is not None and len(names) != J:
        raise RenderInputError(f"motion3d: {len(names)} joint names for {J} joints")
    h = figure_height(p)
    sides = [side_from_name(n) for n in names] if names else ["C"] * J
    parts = [body_part(n) for n in names] if names else ["generic"] * J
    stick = names is None
    # bone parent(j) -> j: sized by the part that owns it (the parent's), except that the torso's
    # branches (hips -> thigh, chest -> clavicle / neck) take the child's size
    bone_r = np.zeros(J)
    torso = ("pelvis", "spine")
    for j, pa in enumerate(parents):
        if pa >= 0:
            part = parts[j] if parts[pa] in torso and parts[j] not in torso else parts[pa]
            bone_r[j] = (0.011 if stick else _PART_RADIUS[part]) * h
    lengths = np.array([np.linalg.norm(p[0, j] - p[0, pa]) if pa >= 0 else 0.0 for j, pa in enumerate(parents)])
    bone_r = np.where(lengths > 1e-3, bone_r, 0.0)
    joint_r = np.zeros(J)
    for j, pa in enumerate(parents):
        if pa >= 0 and bone_r[j] > 0:
            joint_r[j] = max(joint_r[j], bone_r[j])
            joint_r[pa] = max(joint_r[pa], bone_r[j])
    if stick:
        joint_r = np.where(joint_r > 0, 0.018 * h, 0.0)
    head = None
    for j, part in enumerate(parts):
        pa = parents[j]
        if part == "head" and pa >= 0 and parts[pa] == "neck":
            head = [j, round(_HEAD_RADIUS * h, 1), round(0.045 * h, 1)]
            joint_r[j] = 0.0
            break
    base = m.color if m.color is not None else PALETTE[0]
    if isinstance(base, str):
        base = parse_color(base)
    left, right = derive_side_colors(tuple(float(v) for v in base))  # type: ignore[arg-type]
    centre = 0.5 * (p.min(axis=1) + p.max(axis=1))[:, [0, 2]]
    centre = _gaussian_smooth(centre, RenderSettings().follow_smoothing_s * fps)
    reach = float(np.linalg.norm(p[..., [0, 2]] - centre[:, None, :], axis=-1).max())
    obj = {
        "version": 1, "fps": fps, "frames": T, "joints": J, "parents": parents, "unit": 0.1,
        "positions": np.rint(p * 10.0).astype(np.int64).reshape(-1).tolist(),
        "centre": np.rint(centre * 10.0).astype(np.int64).reshape(-1).tolist(),
        "height": round(h, 1), "sides": "".join(sides),
        "radius": np.round(bone_r, 2).tolist(), "joint_radius": np.round(joint_r, 2).tolist(), "head": head,
        "colors": {"C": _hex(base), "L": _hex(left), "R": _hex(right)},
    }
    body = json.dumps(obj, separators=(",", ":"), allow_nan=False).replace("<", "\\u003c")
    key = hashlib.sha256(body.encode("utf-8")).hexdigest()[:16]
    text = ("window.FLOWREEL_MOTIONS = window.FLOWREEL_MOTIONS || {};\n"
            f'window.FLOWREEL_MOTIONS["{key}"] = {body};\n')
    stats = {"y_lo": min(0.0, float(p[..., 1].min())), "y_hi": float(p[..., 1].max()),
             "reach": reach, "pad": 0.16 * max(float(np.ptp(p[..., 1], axis=1).max()), 1.0)}
    return key, text.encode("utf-8"), stats


def _write_motions(page_path: Path, page: ComparisonPage, motion_dir: str) -> tuple[dict[int, dict], list[dict | None]]:
    """Write the viewer data files of a page's clips into `<page dir>/<motion_dir>/` (atomic, skipped
    when a file of that content exists) and drop files there that no clip uses any more.
    Returns ({id(clip): {"src", "key"} or {"error"}}, per row the shared view {y_lo, y_hi, reach,
    pad} or None)."""
    folder = page_path.parent / motion_dir
    out: dict[int, dict] = {}
    views: list[dict | None] = []
    keep: set[str] = set()
    for r in page.rows:
        stats = []
        for c in r.clips:
            if c is None or c.motion3d is None:
                continue
            try:
                key, data, st = motion_script(c.motion3d)
            except RenderInputError as exc:  # the cell says so; the page and the other viewers still work
                out[id(c)] = {"error": str(exc)}
                continue
            name = f"{key}.js"
            target = folder / name
            if name not in keep and not (target.is_file() and target.stat().st_size == len(data)):
                _atomic_write_bytes(target, data)
            keep.add(name)
            out[id(c)] = {"src": f"{Path(motion_dir).as_posix()}/{name}", "key": key}
            stats.append(st)
        views.append({"y_lo": round(min(s["y_lo"] for s in stats), 1),
                      "y_hi": round(max(s["y_hi"] for s in stats), 1),
                      "reach": round(max(s["reach"] for s in stats), 1),
                      "pad": round(max(s["pad"] for s in stats), 1)} if stats else None)
    if folder.is_dir():
        for f in folder.iterdir():
            if _MOTION_KEY_RE.match(f.name) and f.name not in keep:
                f.unlink(missing_ok=True)
        with contextlib.suppress(OSError):
            folder.rmdir()  # only when empty
    return out, views


def write_comparison_page(path: str | Path, page: ComparisonPage, assets: str = "assets",
                          motion_dir: str | None = None) -> Path:
    """Write a comparison page: one synchronised-playback block per row (see report.js).

    `assets` is the relative URL of the folder holding report.css / report.js / viewer.js (see
    copy_assets). Clips with `motion3d` get a 3D viewer; their data files go to `motion_dir`
    (relative to the page's folder; default `<page stem>.motion`).
    """
    path = Path(path)
    motions, views = _write_motions(path, page, motion_dir or f"{path.stem}.motion")
    viewer = any("key" in m for m in motions.values())
    rows = []
    for i, r in enumerate(page.rows):
        fps = next((c.fps for c in r.clips if c is not None and c.video), 30.0)
        # the row's frame count in the row's fps (clips may have other rates: they sync by time)
        frames = max([int(round(c.frames * fps / c.fps)) for c in r.clips if c is not None and c.video and c.fps]
                     or [0])
        start = min(max(int(r.start), 0), max(frames - 1, 0))
        clips = [_clip_context(c) for c in r.clips]
        for c, cc in zip(r.clips, clips):
            if cc is not None:
                cc["motion"] = motions.get(id(c))
        rows.append({"r": r, "i": i, "fps": fps, "frames": frames, "start": start, "clips": clips,
                     "view": views[i]})
    data = {"rows": [{"label": x["r"].label, "fps": x["fps"], "frames": x["frames"], "start": x["start"],
                      "view": x["view"]} for x in rows]}
    ncols = max([len(page.columns)] + [len(r.clips) for r in page.rows])
    ctx = {"page": page, "rows": rows, "data": data, "assets": assets, "ncols": ncols, "viewer": viewer,
           "params": _table(page.rows, "params"), "metrics": _table(page.rows, "metrics")}
    return render_template("comparison.html", ctx, path)


def write_index_page(path: str | Path, page: IndexPage, assets: str = "assets") -> Path:
    """Write a job's index page: links to comparisons and studies, the task table, run facts."""
    return render_template("index.html", {"page": page, "assets": assets}, path)
