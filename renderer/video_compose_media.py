"""Media of a supplementary video's sections: clips decoded by ffmpeg straight into a cell (scaled to
fit, padded with the video's background, resampled to the video's fps), and the side files of a
built video (WebVTT, PNG stills).

Why streaming: a section may show a 1080p cell of a long clip; decoding it whole would hold
gigabytes, so a clip is read frame by frame from one ffmpeg process and restarted only when the
section jumps back (a `repeat`). Frame indices are in frames of the video's fps.
"""

from __future__ import annotations

import subprocess
from pathlib import Path
from typing import Sequence

import numpy as np

from renderer.encode import ffmpeg_exe, save_png
from renderer.errors import RenderInputError
from renderer.video_compose import BACKGROUND, _rgb8, blank
from renderer.video_compose_encode import webvtt

MAX_CELL_PIXELS = 4096 * 4096  # a cell's frame is allocated per read: bounded before ffmpeg is started


class ClipSource:
    """A video file as a cell source: `frame(k)` is the clip at time k / fps, [h, w, 3] uint8, the
    picture fitted inside w x h (aspect kept, background bars). Past the clip's end: its last frame.
    `n_frames`: the clip's length in frames of `fps` (the caller knows it from the render)."""

    def __init__(self, path: str | Path, width: int, height: int, fps: float, n_frames: int):
        if width < 2 or height < 2 or width * height > MAX_CELL_PIXELS:
            raise RenderInputError(f"cell size {width}x{height} is outside 2..{MAX_CELL_PIXELS} pixels")
        self.path = Path(path)
        if not self.path.is_file():
            raise RenderInputError(f"{self.path}: no such video file")
        self.w, self.h, self.fps = int(width), int(height), float(fps)
        self.n_frames = max(1, int(n_frames))
        self._proc: subprocess.Popen | None = None
        self._pos = -1
        self._last: np.ndarray | None = None
        self._eof = False

    def _filters(self) -> str:
        r, g, b = _rgb8(BACKGROUND)
        return (f"fps={self.fps:.6g},scale={self.w}:{self.h}:force_original_aspect_ratio=decrease:flags=area,"
                f"pad={self.w}:{self.h}:(ow-iw)/2:(oh-ih)/2:color=0x{r:02x}{g:02x}{b:02x},format=rgb24")

    def _restart(self) -> None:
        self.close()
        cmd = [ffmpeg_exe(), "-hide_banner", "-nostdin", "-loglevel", "error", "-threads", "1", "-i", str(self.path),
               "-map", "0:v:0", "-vf", self._filters(), "-f", "rawvideo", "-pix_fmt", "rgb24", "-"]
        self._proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                      stderr=subprocess.DEVNULL, bufsize=self.w * self.h * 3)
        self._pos, self._eof = -1, False

    def frame(self, k: int) -> np.ndarray:
        if self._proc is None or k < self._pos:
            self._restart()
        assert self._proc is not None and self._proc.stdout is not None
        size = self.w * self.h * 3
        while self._pos < k and not self._eof:
            buf = self._proc.stdout.read(size)
            if len(buf) < size:
                self._eof = True
                break
            self._last = np.frombuffer(buf, dtype=np.uint8).reshape(self.h, self.w, 3)
            self._pos += 1
        if self._last is None:
            self._last = blank(self.w, self.h)
        return self._last

    def close(self) -> None:
        if self._proc is not None:
            if self._proc.poll() is None:
                self._proc.kill()
            self._proc.wait()
            if self._proc.stdout is not None:
                self._proc.stdout.close()
            self._proc = None

    def __del__(self) -> None:  # a section that raised mid-way still ends its decoders
        try:
            self.close()
        except Exception:  # noqa: BLE001
            pass


def close_sources(sources: Sequence[object | None]) -> None:
    for s in sources:
        close = getattr(s, "close", None)
        if close is not None:
            close()


def write_vtt(path: str | Path, cues: Sequence[tuple[float, float, str]]) -> Path:
    """A WebVTT file (atomic write, UTF-8)."""
    from renderer.report import write_text_atomic

    write_text_atomic(path, webvtt(cues))
    return Path(path)


def write_png(path: str | Path, img: np.ndarray) -> Path:
    return save_png(path, img)
