"""Public rendering functions: videos, PNG frames, posters, thumbnails, grids, filmstrips.

All take a `Scene` (or a list of them for grids) and `RenderSettings`; all write atomically and
stream frames (memory flat in the number of frames). One GL context per process is reused.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np

from renderer.encode import VideoWriter, save_png, write_png_sequence, write_thumbnail
from renderer.errors import RenderInputError
from renderer.frames import FrameStream
from renderer.scene import Character, Scene
from renderer.settings import MAX_SIDE, RenderSettings
from renderer.text import label_image

Progress = Callable[[int], object] | None


@dataclass
class RenderResult:
    """What was written and how long it took (seconds). `render_s` is time spent drawing frames,
    `encode_wait_s` the time spent blocked on the encoder (ffmpeg runs in parallel)."""

    path: Path
    frames: int
    fps: float
    width: int
    height: int
    seconds: float
    render_s: float = 0.0
    encode_wait_s: float = 0.0
    notes: list[str] = field(default_factory=list)
    platform: str = ""
    gl_renderer: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def backend(self) -> str:
        """Who drew the frames: "raster" (numpy + OpenCV) or the GL platform ("egl", "osmesa")."""
        return self.platform

    def to_dict(self) -> dict:
        return {"path": str(self.path), "frames": self.frames, "fps": self.fps, "width": self.width,
                "height": self.height, "seconds": round(self.seconds, 4), "render_s": round(self.render_s, 4),
                "encode_wait_s": round(self.encode_wait_s, 4), "notes": self.notes, "platform": self.platform,
                "gl_renderer": self.gl_renderer, "backend": "raster" if self.platform == "raster" else "gl",
                **self.extra}


def _as_scene(scene: Scene | Character | Sequence[Character]) -> Scene:
    if isinstance(scene, Scene):
        return scene
    if isinstance(scene, Character):
        return Scene([scene])
    return Scene(list(scene))


def _codec_for(path: Path, settings: RenderSettings) -> str:
    suf = path.suffix.lower()
    if suf == ".webm":
        return "vp9"
    if suf in (".mp4", ".m4v", ".mov"):
        return "h264"
    raise RenderInputError(f"{path}: video files must end in .mp4 (H.264) or .webm (VP9)")


def _stream_to_video(frames: Iterator[np.ndarray], n: int, path: Path, width: int, height: int, fps: float,
                     settings: RenderSettings, progress: Progress) -> tuple[float, float]:
    codec = _codec_for(path, settings)
    render_s = wait_s = 0.0
    with VideoWriter(path, width, height, fps, codec=codec, crf=settings.crf, preset=settings.preset,
                     threads=settings.encoder_threads) as vw:
        for _ in range(n):
            t0 = time.perf_counter()
            img = next(frames)
            t1 = time.perf_counter()
            vw.write(img)
            t2 = time.perf_counter()
            render_s += t1 - t0
            wait_s += t2 - t1
            if progress is not None:
                progress(1)
    return render_s, wait_s


def render_video(scene: Scene | Character | Sequence[Character], settings: RenderSettings | None,
                 path: str | Path, progress: Progress = None) -> RenderResult:
    """Render `scene` to an H.264 .mp4 (yuv420p, +faststart) or VP9 .webm at `path`."""
    path = Path(path)
    t0 = time.perf_counter()
    with FrameStream(_as_scene(scene), settings) as fs:
        render_s, wait_s = _stream_to_video(iter(fs), fs.n_frames, path, fs.width, fs.height, fs.fps,
                                            fs.settings, progress)
        return RenderResult(path=path, frames=fs.n_frames, fps=fs.fps, width=fs.width, height=fs.height,
                            seconds=time.perf_counter() - t0, render_s=render_s, encode_wait_s=wait_s,
                            notes=fs.notes, platform=fs.backend.platform, gl_renderer=fs.backend.renderer)


def render_frames(scene: Scene | Character | Sequence[Character], settings: RenderSettings | None = None,
                  directory: str | Path | None = None, frames: Sequence[int] | None = None,
                  progress: Progress = None) -> list[np.ndarray] | list[Path]:
    """Frames as uint8 RGB arrays [H, W, 3] or, with `directory`, as a PNG sequence
    (frame_00000.png ...). `frames` picks output frame indices (default: all)."""
    with FrameStream(_as_scene(scene), settings) as fs:
        idx = list(range(fs.n_frames)) if frames is None else [int(k) for k in frames]

        def gen() -> Iterator[np.ndarray]:
            for k in idx:
                img = fs.frame(k)
                if progress is not None:
                    progress(1)
                yield img

        if directory is None:
            return list(gen())
        return write_png_sequence(gen(), directory)


def poster_index(frame: int | str | None, n_frames: int) -> int:
    """The output frame a poster shows: "first" = 0, "middle" (or None) = n // 2, an index clamped
    to the clip. Pages start their scrubber and counter at the same index."""
    n = max(1, int(n_frames))
    if frame is None or frame == "middle":
        k = n // 2
    elif frame == "first":
        k = 0
    elif isinstance(frame, str) and frame.strip().isdigit():
        k = int(frame)
    elif isinstance(frame, int) and not isinstance(frame, bool):
        k = frame
    else:
        raise RenderInputError(f"poster frame {frame!r}: expected 'first', 'middle' or a frame index")
    return min(max(k, 0), n - 1)


def render_poster(scene: Scene | Character | Sequence[Character], settings: RenderSettings | None,
                  path: str | Path, frame: int | str | None = None) -> Path:
    """One frame as PNG: `frame` is an output frame index, "first" or "middle" (default)."""
    with FrameStream(_as_scene(scene), settings) as fs:
        return save_png(path, fs.frame(poster_index(frame, fs.n_frames)))


def render_thumbnail(scene: Scene | Character | Sequence[Character], settings: RenderSettings | None,
                     path: str | Path, width: int = 256, fps: float = 12.0, max_seconds: float = 8.0) -> Path:
    """Looping animated GIF or WebP (by suffix), `width` px wide, at most `max_seconds` long."""
    s = (settings or RenderSettings())
    aspect = s.height / s.width
    w = max(16, int(width) // 2 * 2)
    h = max(16, int(round(w * aspect)) // 2 * 2)
    # Render directly at thumbnail size with text scaled down; fps reduced to keep files small.
    s = s.replace(width=w, height=h, fps=fps, show_frame_counter=False)
    with FrameStream(_as_scene(scene), s) as fs:
        n = min(fs.n_frames, max(1, int(max_seconds * fs.fps)))
        return write_thumbnail((fs.frame(k) for k in range(n)), path, fs.fps, width=None)


# -- grids -------------------------------------------------------------------------------------------
def _grid_shape(n: int, columns: int | None) -> tuple[int, int]:
    cols = columns or (n if n <= 4 else int(math.ceil(math.sqrt(n))))
    cols = max(1, min(cols, n))
    return cols, int(math.ceil(n / cols))


def render_grid(scenes: Sequence[Scene | Character], settings: RenderSettings | None, path: str | Path,
                labels: Sequence[str] | None = None, columns: int | None = None, title: str | None = None,
                progress: Progress = None) -> RenderResult:
    """Several scenes side by side in one video (or PNG of the middle frame for a .png path),
    frame-synced by time: every cell shows the same instant; shorter motions hold their last pose.
    Each cell is settings.width x settings.height; `labels` (default: scene captions or the first
    character's label) are drawn on top of each cell; `title` spans a banner above the grid."""
    if not scenes:
        raise RenderInputError("render_grid needs at least one scene")
    s = settings or RenderSettings()
    s, notes = s.checked()
    scs = [_as_scene(x) for x in scenes]
    fps = s.fps or scs[0].characters[0].fps
    cell = s.replace(fps=fps, caption=None, show_labels=False)
    cols, rows = _grid_shape(len(scs), columns)
    W, H = cols * s.width, rows * s.height
    banner = 0
    if title:
        banner = max(24, int(round(0.085 * s.height))) // 2 * 2
    if max(W, H + banner) > MAX_SIDE:
        raise RenderInputError(f"grid of {cols}x{rows} cells of {s.width}x{s.height} = {W}x{H + banner} px exceeds "
                               f"the {MAX_SIDE} px cap; use a smaller cell size or more rows")
    streams = [FrameStream(sc, cell) for sc in scs]
    t0 = time.perf_counter()
    try:
        n = max(fs.n_frames for fs in streams)
        names = list(labels) if labels is not None else [
            sc.caption or sc.characters[0].label or f"#{i + 1}" for i, sc in enumerate(scs)]
        if len(names) != len(scs):
            raise RenderInputError(f"{len(names)} labels for {len(scs)} grid cells")
        colors = [fs.prepared.characters[0].color for fs in streams]
        title_img = None
        if title:
            strip = np.empty((banner, W, 3), dtype=np.uint8)
            strip[:] = (np.asarray(s.background) * 255).astype(np.uint8)
            title_img = label_image(strip, title, None, font_size=max(10, int(banner * 0.45)), where="top")

        def frames() -> Iterator[np.ndarray]:
            for k in range(n):
                out = np.empty((H + banner, W, 3), dtype=np.uint8)
                out[:] = (np.asarray(s.background) * 255).astype(np.uint8)
                if title_img is not None:
                    out[:banner] = title_img
                for i, fs in enumerate(streams):
                    r, c = divmod(i, cols)
                    img = fs.frame(min(k, fs.n_frames - 1))
                    if names[i]:
                        img = label_image(img, names[i], colors[i], where="bottom")
                    out[banner + r * s.height: banner + (r + 1) * s.height, c * s.width:(c + 1) * s.width] = img
                yield out

        path = Path(path)
        if path.suffix.lower() == ".png":
            it = frames()
            for _ in range(n // 2):
                next(it)
            save_png(path, next(it))
            return RenderResult(path=path, frames=1, fps=fps, width=W, height=H + banner,
                                seconds=time.perf_counter() - t0, notes=notes)
        render_s, wait_s = _stream_to_video(frames(), n, path, W, H + banner, fps, s, progress)
        return RenderResult(path=path, frames=n, fps=fps, width=W, height=H + banner,
                            seconds=time.perf_counter() - t0, render_s=render_s, encode_wait_s=wait_s,
                            notes=notes + [x for fs in streams for x in fs.notes],
                            platform=streams[0].backend.platform, gl_renderer=streams[0].backend.renderer,
                            extra={"columns": cols, "rows": rows})
    finally:
        for fs in streams:
            fs.close()
