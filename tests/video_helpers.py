"""Test media: real H.264 files from synthetic frames (shared by the report and viewer tests)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_h264(path: Path, n_frames: int, color: tuple[int, int, int], size: tuple[int, int] = (96, 64),
               fps: float = 30.0) -> Path:
    """A real H.264/yuv420p MP4 (+faststart) of `n_frames` frames of `color` with a white bar that
    moves two columns per frame, so every frame differs."""
    import imageio_ffmpeg

    w, h = size
    writer = imageio_ffmpeg.write_frames(str(path), (w, h), fps=fps, codec="libx264", pix_fmt_out="yuv420p",
                                         macro_block_size=16, output_params=["-movflags", "+faststart"])
    writer.send(None)
    for i in range(n_frames):
        f = np.zeros((h, w, 3), np.uint8)
        f[:] = color
        f[:, (2 * i) % w] = 255
        writer.send(f)
    writer.close()
    return path
