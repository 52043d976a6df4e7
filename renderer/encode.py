"""Video and image output through the ffmpeg binary shipped in imageio-ffmpeg.

Frames are streamed raw into ffmpeg's stdin, so memory stays flat in the number of frames. They go
in as yuv420p, converted by OpenCV (BT.601 limited range, what ffmpeg's own rgb24 -> yuv420p
conversion gives: flat colours decode to the same values): half the bytes through the pipe and no
swscale pass in ffmpeg, which was about 40 % of ffmpeg's CPU time at 512x512 with x264 ultrafast
(`python benchmarks/render.py`, the flowreel_rgb24_input row).
Browser-safe H.264: `-c:v libx264 -pix_fmt yuv420p -movflags +faststart` (even sizes; without
yuv420p x264 writes 4:4:4, which browsers refuse). WebM uses VP9. Files are written to a temporary
name beside the target and renamed when ffmpeg has finished (atomic). Also: GIF / animated WebP
thumbnails, PNG sequences, and `probe_video` to decode files back for tests.
"""

from __future__ import annotations

import os
import queue
import re
import struct
import subprocess
import tempfile
import threading
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np
from PIL import Image

from renderer.errors import EncoderError, RenderInputError
from renderer.settings import H264_CRF, H264_PRESET, H264_TUNE


def ffmpeg_exe() -> str:
    try:
        import imageio_ffmpeg

        return imageio_ffmpeg.get_ffmpeg_exe()
    except Exception as exc:  # imageio-ffmpeg missing or binary missing
        raise EncoderError(f"ffmpeg not available from imageio-ffmpeg ({exc}); pip install imageio-ffmpeg") from exc


def tmp_beside(path: Path, suffix: str) -> Path:
    """A fresh temporary file in the target's directory (same filesystem, so os.replace is atomic)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".tmp" + suffix, dir=path.parent)
    os.close(fd)
    return Path(name)


def _umask() -> int:
    m = os.umask(0)
    os.umask(m)
    return m


def finalize(tmp: Path, path: Path) -> Path:
    """Give the temporary file normal permissions (mkstemp makes 0600) and move it into place."""
    os.chmod(tmp, 0o666 & ~_umask())
    os.replace(tmp, path)
    return path




def encoder_args(codec: str, crf: int | None, preset: str = H264_PRESET, threads: int = 0,
                 tune: str | None = H264_TUNE) -> list[str]:
    """ffmpeg output options. H.264 defaults come from renderer.settings (H264_PRESET, H264_TUNE,
    H264_CRF); `tune` None or "" = no x264 tune."""
    if codec == "h264":
        args = ["-c:v", "libx264", "-preset", preset, *(["-tune", tune] if tune else []),
                "-crf", str(H264_CRF if crf is None else crf),
                "-pix_fmt", "yuv420p", "-movflags", "+faststart", "-f", "mp4"]
    elif codec == "vp9":
        args = ["-c:v", "libvpx-vp9", "-b:v", "0", "-crf", str(34 if crf is None else crf),
                "-deadline", "realtime", "-cpu-used", "8", "-row-mt", "1", "-pix_fmt", "yuv420p", "-f", "webm"]
    else:
        raise RenderInputError(f"codec={codec!r}; expected h264 or vp9")
    if threads:
        args = ["-threads", str(threads)] + args
    return args


INPUT_FORMATS = ("yuv420p", "rgb24")   # what VideoWriter pipes into ffmpeg


class VideoWriter:
    """Context manager: `with VideoWriter(path, w, h, fps) as vw: vw.write(frame)`.

    frame: [H, W, 3] uint8 RGB, top row first. The output appears at `path` only on success.

    pipelined (default): `write` copies the frame into a bounded queue (`queue_frames` deep) and a
    writer thread feeds ffmpeg's stdin, so the caller renders frame N+1 while ffmpeg takes frame N
    (the pipe write releases the GIL); memory stays flat (at most queue_frames + 1 frames held).
    The encoded video is the same as without pipelining (tested by decoding both back).
    """

    def __init__(self, path: str | Path, width: int, height: int, fps: float, codec: str = "h264",
                 crf: int | None = None, preset: str = H264_PRESET, threads: int = 0,
                 tune: str | None = H264_TUNE, pipelined: bool = True, queue_frames: int = 2,
                 input_format: str = "yuv420p"):
        if width % 2 or height % 2:
            raise RenderInputError(f"video size {width}x{height} must be even for yuv420p")
        self.path = Path(path)
        self.width, self.height, self.fps = width, height, fps
        self.frames = 0
        if input_format not in INPUT_FORMATS:
            raise RenderInputError(f"input_format={input_format!r}; expected one of {', '.join(INPUT_FORMATS)}")
        self.input_format = input_format
        suffix = ".mp4" if codec == "h264" else ".webm"
        self._tmp = tmp_beside(self.path, suffix)
        self._log = tempfile.TemporaryFile()
        cmd = [ffmpeg_exe(), "-y", "-hide_banner", "-loglevel", "error", "-f", "rawvideo",
               "-pix_fmt", input_format, "-s", f"{width}x{height}", "-framerate", f"{fps:.6g}", "-i", "-", "-an",
               *encoder_args(codec, crf, preset, threads, tune), str(self._tmp)]
        self.cmd = cmd
        self.pipelined = bool(pipelined)
        self._queue: queue.Queue | None = None
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        try:
            self._proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
                                          stderr=self._log)
        except OSError as exc:
            self._cleanup()
            raise EncoderError(f"cannot start ffmpeg: {exc}") from exc
        if self.pipelined:
            self._queue = queue.Queue(maxsize=max(1, int(queue_frames)))
            self._thread = threading.Thread(target=self._pump, name="flowreel-ffmpeg-writer", daemon=True)
            self._thread.start()

    def _pump(self) -> None:
        """Writer thread: frames from the queue into ffmpeg's stdin until None. After a failed write
        it keeps draining the queue (discarding) so that the producer never blocks on a dead encoder."""
        assert self._queue is not None and self._proc.stdin is not None
        while True:
            item = self._queue.get()
            if item is None:
                return
            if self._error is None:
                try:
                    self._proc.stdin.write(self._raw(item))
                except Exception as exc:   # BrokenPipe/OSError when ffmpeg died; never let the thread die
                    self._error = exc

    def _stop_thread(self) -> None:
        if self._thread is not None:
            assert self._queue is not None
            self._queue.put(None)
            self._thread.join()
            self._thread = None

    def _fail(self, exc: BaseException) -> None:
        self._stop_thread()
        self._proc.wait()
        msg = self._stderr_tail()
        self._cleanup()
        raise EncoderError(f"ffmpeg stopped while encoding {self.path}: {msg or exc}") from exc

    def write(self, frame: np.ndarray) -> None:
        if frame.shape != (self.height, self.width, 3) or frame.dtype != np.uint8:
            raise RenderInputError(f"frame must be uint8 [{self.height}, {self.width}, 3], got {frame.dtype} {frame.shape}")
        if self._queue is not None:
            if self._error is not None:
                self._fail(self._error)
            # a copy: the caller may reuse or change its array once write() has returned; the
            # conversion runs in the writer thread (OpenCV releases the GIL), beside the renderer
            self._queue.put(np.array(frame, order="C", copy=True))
            self.frames += 1
            return
        try:
            assert self._proc.stdin is not None
            self._proc.stdin.write(self._raw(frame))
        except (BrokenPipeError, OSError) as exc:
            self._fail(exc)
        self.frames += 1

    def _raw(self, frame: np.ndarray) -> memoryview:
        """The bytes of one RGB frame [H, W, 3] in the input format (yuv420p: H * W * 3 / 2 bytes)."""
        if self.input_format == "yuv420p":
            import cv2

            return memoryview(cv2.cvtColor(frame, cv2.COLOR_RGB2YUV_I420)).cast("B")
        return memoryview(np.ascontiguousarray(frame)).cast("B")

    def _stderr_tail(self) -> str:
        self._log.seek(0)
        return self._log.read().decode("utf-8", "replace").strip()[-2000:]

    def close(self) -> Path:
        assert self._proc.stdin is not None
        self._stop_thread()
        try:
            self._proc.stdin.close()
        except OSError:
            pass
        rc = self._proc.wait()
        if self._error is not None and rc == 0:
            rc = -1
        if rc != 0 or self.frames == 0:
            msg = self._stderr_tail() or ("no frames written" if self.frames == 0 else f"exit code {rc}")
            self._cleanup()
            raise EncoderError(f"ffmpeg failed writing {self.path}: {msg}")
        finalize(self._tmp, self.path)
        self._log.close()
        return self.path

    def abort(self) -> None:
        try:
            self._proc.kill()
            self._proc.wait()
            self._stop_thread()   # its pending write fails on the dead pipe; the rest is drained
        finally:
            self._cleanup()

    def _cleanup(self) -> None:
        try:
            self._tmp.unlink()
        except FileNotFoundError:
            pass
        try:
            self._log.close()
        except Exception:
            pass

    def __enter__(self) -> "VideoWriter":
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def save_png(path: str | Path, img: np.ndarray) -> Path:
    """Atomic PNG write of [H, W, 3|4] uint8."""
    path = Path(path)
    tmp = tmp_beside(path, ".png")
    try:
        Image.fromarray(np.ascontiguousarray(img)).save(tmp, format="PNG", optimize=False, compress_level=6)
        finalize(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def write_png_sequence(frames: Iterable[np.ndarray], directory: str | Path, prefix: str = "frame") -> list[Path]:
    """frame_00000.png ... into `directory` (created)."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    out = []
    for k, f in enumerate(frames):
        out.append(save_png(d / f"{prefix}_{k:05d}.png", f))
    return out


def write_thumbnail(frames: Iterable[np.ndarray], path: str | Path, fps: float, width: int | None = 256,
                    frame_step: int = 1) -> Path:
    """Animated GIF (palette per clip, via ffmpeg palettegen) or animated WebP, by suffix;
    looped, downscaled to `width` px wide (keeps aspect)."""
    path = Path(path)
    kind = path.suffix.lower()
    if kind not in (".gif", ".webp"):
        raise RenderInputError(f"thumbnail must be .gif or .webp, got {path.name}")
    it: Iterator[np.ndarray] = iter(frames)
    first = next(it, None)
    if first is None:
        raise RenderInputError("no frames for the thumbnail")
    H, W = first.shape[:2]
    scale = f"scale={width}:-2:flags=lanczos" if width and width < W else "null"
    out_fps = fps / max(1, frame_step)
    tmp = tmp_beside(path, kind)
    if kind == ".gif":
        vf = f"{scale},split[a][b];[a]palettegen=stats_mode=diff:max_colors=128[p];[b][p]paletteuse=dither=bayer:bayer_scale=4"
        enc = ["-filter_complex", vf, "-loop", "0", "-f", "gif"]
    else:
        enc = ["-vf", scale, "-c:v", "libwebp_anim", "-lossless", "0", "-q:v", "70", "-loop", "0", "-f", "webp"]
    log = tempfile.TemporaryFile()
    cmd = [ffmpeg_exe(), "-y", "-hide_banner", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24",
           "-s", f"{W}x{H}", "-framerate", f"{out_fps:.6g}", "-i", "-", *enc, str(tmp)]
    proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=log)
    assert proc.stdin is not None
    try:
        for k, f in enumerate([first]):
            proc.stdin.write(np.ascontiguousarray(f).tobytes())
        for k, f in enumerate(it, start=1):
            if k % max(1, frame_step) == 0:
                proc.stdin.write(np.ascontiguousarray(f).tobytes())
        proc.stdin.close()
    except (BrokenPipeError, OSError):
        pass
    rc = proc.wait()
    if rc != 0:
        log.seek(0)
        msg = log.read().decode("utf-8", "replace")[-2000:]
        tmp.unlink(missing_ok=True)
        raise EncoderError(f"ffmpeg failed writing {path}: {msg}")
    finalize(tmp, path)
    return path


_STREAM_RE = re.compile(r"Stream #\d+:\d+.*?: Video: (?P<codec>\w+)(?P<rest>.*)")


def probe_video(path: str | Path) -> dict:
    """Decode `path` completely with ffmpeg and report codec, pix_fmt, size, fps, frame count,
    duration (s) and the MP4 top-level box order (to check +faststart: moov before mdat)."""
    path = Path(path)
    if not path.is_file():
        raise RenderInputError(f"{path}: no such video file")
    proc = subprocess.run([ffmpeg_exe(), "-hide_banner", "-nostdin", "-i", str(path), "-map", "0:v:0",
                           "-f", "null", "-"], capture_output=True, text=True)
    err = proc.stderr
    info: dict = {"path": str(path), "ok": proc.returncode == 0}
    m = _STREAM_RE.search(err)
    if m:
        info["codec"] = m.group("codec")
        rest = m.group("rest")
        pf = re.search(r",\s*(yuv\w+|rgb\w+|gbr\w+|gray\w*|bgr\w+|pal8)", rest)
        info["pix_fmt"] = pf.group(1) if pf else None
        sz = re.search(r",\s*(\d{2,5})x(\d{2,5})", rest)
        if sz:
            info["width"], info["height"] = int(sz.group(1)), int(sz.group(2))
        fr = re.search(r",\s*([\d.]+)\s*fps", rest)
        info["fps"] = float(fr.group(1)) if fr else None
    frames = re.findall(r"frame=\s*(\d+)", err)
    info["frames"] = int(frames[-1]) if frames else 0
    du = re.search(r"Duration:\s*(\d+):(\d+):([\d.]+)", err)
    if du:
        info["duration"] = int(du.group(1)) * 3600 + int(du.group(2)) * 60 + float(du.group(3))
    if path.suffix.lower() in (".mp4", ".m4v", ".mov"):
        info["boxes"] = mp4_top_level_boxes(path)
    if not info["ok"]:
        info["error"] = err[-2000:]
    return info


def mp4_top_level_boxes(path: str | Path) -> list[str]:
    """Types of the top-level ISO-BMFF boxes in file order (e.g. ['ftyp', 'moov', 'free', 'mdat'])."""
    out: list[str] = []
    with open(path, "rb") as f:
        size_total = os.fstat(f.fileno()).st_size
        pos = 0
        while pos + 8 <= size_total and len(out) < 64:
            f.seek(pos)
            hdr = f.read(8)
            size, typ = struct.unpack(">I4s", hdr)
            if size == 1:
                size = struct.unpack(">Q", f.read(8))[0]
            elif size == 0:
                size = size_total - pos
            out.append(typ.decode("latin-1"))
            if size < 8:
                break
            pos += size
    return out


def read_video_frames(path: str | Path) -> Iterator[np.ndarray]:
    """Decode a video back into uint8 RGB frames [H, W, 3] (for tests)."""
    import imageio_ffmpeg

    gen = imageio_ffmpeg.read_frames(str(path), pix_fmt="rgb24")
    meta = next(gen)
    w, h = meta["size"]
    for buf in gen:
        yield np.frombuffer(buf, dtype=np.uint8).reshape(h, w, 3)
