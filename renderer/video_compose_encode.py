"""Encoding a supplementary video: each section to its own H.264 MP4 with one fixed set of encoder
parameters, then the sections joined by ffmpeg's concat demuxer without re-encoding (stream copy),
with chapter marks (an FFMETADATA file), `+faststart`, and in anonymous mode no container metadata
beyond what the codec itself writes.

Why one parameter set: the concat demuxer takes the first file's codec configuration (SPS/PPS) for
all of them, so sections may only be joined by copy when they were encoded alike (size, fps, pixel
format, profile, rate control). Every section starts with an IDR frame, so a chapter start is a
clean seek point.

Rate: `EncodeParams.crf` with a `maxrate` cap (one pass), or `bitrate` with two passes (x264's
stats file) where the one-pass result missed the size budget. Rates are in kbit/s.
"""

from __future__ import annotations

import os
import subprocess
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from renderer.encode import ffmpeg_exe, finalize, tmp_beside
from renderer.errors import EncoderError, RenderInputError

PRESET = "veryfast"   # x264 preset of video sections (smaller files than the per-task "ultrafast")
TUNE = "animation"    # flat backgrounds and line art
GOP_SECONDS = 2.0     # keyframe interval inside a section (seek granularity of players)
BITEXACT = ["-fflags", "+bitexact", "-flags:v", "+bitexact"]  # no "Lavf"/"Lavc" version strings
THREADS = 2           # x264 threads: the bitstream depends slightly on it, so one value keeps sections reproducible


@dataclass(frozen=True)
class EncodeParams:
    """The one parameter set of every section of a video (part of each section's cache key)."""

    width: int
    height: int
    fps: float
    crf: int | None = 20
    maxrate_kbps: int | None = None
    bitrate_kbps: int | None = None   # set: two-pass average bitrate instead of CRF
    preset: str = PRESET
    tune: str = TUNE

    @property
    def passes(self) -> int:
        return 2 if self.bitrate_kbps else 1

    def to_dict(self) -> dict:
        return {**asdict(self), "passes": self.passes}

    def x264_args(self) -> list[str]:
        gop = max(1, int(round(GOP_SECONDS * self.fps)))
        args = ["-c:v", "libx264", "-preset", self.preset, *(["-tune", self.tune] if self.tune else []),
                "-g", str(gop), "-keyint_min", str(gop), "-sc_threshold", "0", "-pix_fmt", "yuv420p",
                "-profile:v", "high", "-threads", str(THREADS), "-x264-params", "stitchable=1"]
        if self.bitrate_kbps:
            args += ["-b:v", f"{self.bitrate_kbps}k", "-maxrate", f"{int(self.bitrate_kbps * 1.5)}k",
                     "-bufsize", f"{int(self.bitrate_kbps * 2)}k"]
        else:
            args += ["-crf", str(self.crf if self.crf is not None else 20)]
            if self.maxrate_kbps:
                args += ["-maxrate", f"{self.maxrate_kbps}k", "-bufsize", f"{self.maxrate_kbps * 2}k"]
        return args


def _run(cmd: list[str], stdin_frames: Iterable[np.ndarray] | None, what: str, shape: tuple[int, int]) -> int:
    """Run ffmpeg, feeding raw RGB frames [H, W, 3] on stdin; returns the number of frames fed."""
    log = tempfile.TemporaryFile()
    try:
        proc = subprocess.Popen(cmd, stdin=subprocess.PIPE if stdin_frames is not None else subprocess.DEVNULL,
                                stdout=subprocess.DEVNULL, stderr=log)
    except OSError as exc:
        raise EncoderError(f"cannot start ffmpeg for {what}: {exc}") from exc
    n = 0
    try:
        if stdin_frames is not None:
            assert proc.stdin is not None
            H, W = shape
            try:
                for f in stdin_frames:
                    if f.shape != (H, W, 3) or f.dtype != np.uint8:
                        raise RenderInputError(f"{what}: frame {n} is {f.dtype} {f.shape}, expected uint8 [{H}, {W}, 3]")
                    proc.stdin.write(memoryview(np.ascontiguousarray(f)).cast("B"))
                    n += 1
            except (BrokenPipeError, OSError):
                pass
            finally:
                try:
                    proc.stdin.close()
                except OSError:
                    pass
        rc = proc.wait()
    except BaseException:
        proc.kill()
        proc.wait()
        raise
    if rc != 0:
        log.seek(0)
        raise EncoderError(f"ffmpeg failed ({what}): {log.read().decode('utf-8', 'replace').strip()[-1500:]}")
    log.close()
    return n


def encode_section(frames: Callable[[], Iterable[np.ndarray]], path: str | Path, p: EncodeParams) -> int:
    """Encode the frames `frames()` yields into `path` (atomic). Two-pass parameters call `frames`
    twice (the frames are computed again rather than held: a 1080p minute is 11 GB raw)."""
    if p.width % 2 or p.height % 2:
        raise RenderInputError(f"video size {p.width}x{p.height} must be even for yuv420p")
    path = Path(path)
    head = [ffmpeg_exe(), "-y", "-hide_banner", "-nostdin", "-loglevel", "error", "-f", "rawvideo",
            "-pix_fmt", "rgb24", "-s", f"{p.width}x{p.height}", "-framerate", f"{p.fps:.6g}", "-i", "-", "-an"]
    tmp = tmp_beside(path, ".mp4")
    try:
        if p.passes == 2:
            with tempfile.TemporaryDirectory(prefix="flowreel-2pass-") as d:
                log = os.path.join(d, "x264")
                _run(head + p.x264_args() + ["-pass", "1", "-passlogfile", log, "-f", "null", os.devnull],
                     frames(), f"pass 1 of {path.name}", (p.height, p.width))
                n = _run(head + p.x264_args() + ["-pass", "2", "-passlogfile", log, *BITEXACT,
                                                 "-map_metadata", "-1", "-f", "mp4", str(tmp)],
                         frames(), f"pass 2 of {path.name}", (p.height, p.width))
        else:
            n = _run(head + p.x264_args() + [*BITEXACT, "-map_metadata", "-1", "-f", "mp4", str(tmp)],
                     frames(), path.name, (p.height, p.width))
        if n == 0:
            raise EncoderError(f"no frames for {path.name}")
        finalize(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return n


def _ffmeta_escape(text: str) -> str:
    """FFMETADATA values: '=', ';', '#', '\\' and newlines are escaped with a backslash."""
    out = []
    for ch in text:
        if ch in "=;#\\\n":
            out.append("\\" + ch)
        else:
            out.append(ch)
    return "".join(out)


def ffmetadata(chapters: Sequence[tuple[str, float, float]], title: str | None = None,
               comment: str | None = None) -> str:
    """An FFMETADATA1 text: optional global title / comment and one [CHAPTER] per (title, start s,
    end s), in milliseconds."""
    lines = [";FFMETADATA1"]
    if title:
        lines.append(f"title={_ffmeta_escape(title)}")
    if comment:
        lines.append(f"comment={_ffmeta_escape(comment)}")
    for name, t0, t1 in chapters:
        lines += ["[CHAPTER]", "TIMEBASE=1/1000", f"START={int(round(t0 * 1000))}", f"END={int(round(t1 * 1000))}",
                  f"title={_ffmeta_escape(name)}"]
    return "\n".join(lines) + "\n"


def concat_sections(sections: Sequence[str | Path], path: str | Path, chapters: Sequence[tuple[str, float, float]],
                    title: str | None = None, comment: str | None = None, anonymous: bool = False) -> Path:
    """Join section MP4s (encoded with one EncodeParams) into `path` by stream copy, with chapters
    and `+faststart`. Anonymous: no global metadata (`-map_metadata -1`), bit-exact muxing (no
    muxer version string), neutral handler name; the chapter titles are the section titles."""
    path = Path(path)
    if not sections:
        raise RenderInputError("a video needs at least one section")
    with tempfile.TemporaryDirectory(prefix="flowreel-concat-") as d:
        lst = Path(d) / "list.txt"
        lst.write_text("".join("file '" + str(Path(s).resolve()).replace("'", "'\\''") + "'\n" for s in sections))
        meta = Path(d) / "chapters.txt"
        meta.write_text(ffmetadata(chapters, None if anonymous else title, None if anonymous else comment),
                        encoding="utf-8")
        tmp = tmp_beside(path, ".mp4")
        cmd = [ffmpeg_exe(), "-y", "-hide_banner", "-nostdin", "-loglevel", "error",
               "-f", "concat", "-safe", "0", "-i", str(lst), "-f", "ffmetadata", "-i", str(meta),
               "-map", "0:v:0", "-map_metadata", "1", "-map_chapters", "1",
               "-c", "copy", "-movflags", "+faststart", "-metadata:s:v:0", "handler_name=VideoHandler"]
        if anonymous:
            cmd += [*BITEXACT, "-metadata", "encoder=", "-metadata:s:v:0", "encoder="]
        cmd += ["-f", "mp4", str(tmp)]
        try:
            _run(cmd, None, f"joining {path.name}", (0, 0))
            finalize(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
    return path


def webvtt_time(t: float) -> str:
    ms = int(round(t * 1000))
    h, ms = divmod(ms, 3_600_000)
    m, ms = divmod(ms, 60_000)
    s, ms = divmod(ms, 1000)
    return f"{h:02d}:{m:02d}:{s:02d}.{ms:03d}"


def _vtt_text(text: str) -> str:
    """Cue text: '&', '<' escaped; '-->' cannot occur; blank lines would end the cue."""
    t = text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
    return "\n".join(ln for ln in t.splitlines() if ln.strip()) or " "


def webvtt(cues: Sequence[tuple[float, float, str]]) -> str:
    """A WebVTT file of (start s, end s, text) cues."""
    out = ["WEBVTT", ""]
    for i, (t0, t1, text) in enumerate(cues, start=1):
        out += [str(i), f"{webvtt_time(t0)} --> {webvtt_time(t1)}", _vtt_text(text), ""]
    return "\n".join(out)


# --------------------------------------------------------------------------------------------------
# Reading a built video back (chapters, container tags) with ffmpeg alone (no ffprobe needed)
# --------------------------------------------------------------------------------------------------

def read_ffmetadata(path: str | Path) -> tuple[dict[str, str], list[dict]]:
    """The container's global tags and chapters ({'title', 'start', 'end'} in seconds) as ffmpeg
    reads them (`ffmpeg -i FILE -f ffmetadata -`, the same data `ffprobe -show_chapters` prints).
    The ffmetadata muxer adds its own `encoder=` line to what it prints; it is dropped here."""
    proc = subprocess.run([ffmpeg_exe(), "-hide_banner", "-nostdin", "-loglevel", "error", "-i", str(path),
                           "-f", "ffmetadata", "-"], capture_output=True, text=True)
    if proc.returncode != 0:
        raise EncoderError(f"ffmpeg cannot read {path}: {proc.stderr.strip()[-500:]}")
    tags: dict[str, str] = {}
    chapters: list[dict] = []
    cur: dict | None = None
    for line in proc.stdout.splitlines()[1:]:
        if line == "[CHAPTER]":
            cur = {"timebase": "1/1000"}
            chapters.append(cur)
            continue
        if "=" not in line or line.startswith(";"):
            continue
        k, v = line.split("=", 1)
        (cur if cur is not None else tags)[k.lower()] = v
    tags.pop("encoder", None)  # written by the ffmetadata muxer of this read, not stored in the file
    out = []
    for c in chapters:
        num, den = (int(x) for x in c["timebase"].split("/"))
        out.append({"title": c.get("title", ""), "start": int(c["start"]) * num / den,
                    "end": int(c["end"]) * num / den})
    return tags, out


def stored_tags(path: str | Path) -> dict[str, dict[str, str]]:
    """Every metadata tag ffmpeg shows for the file: {'format': {...}, 'stream0': {...}, ...}
    (parsed from `ffmpeg -i`, the same tags as `ffprobe -show_format -show_streams`)."""
    proc = subprocess.run([ffmpeg_exe(), "-hide_banner", "-nostdin", "-i", str(path)], capture_output=True, text=True)
    out: dict[str, dict[str, str]] = {}
    section = None
    in_meta = False
    for line in proc.stderr.splitlines():
        s = line.strip()
        if line.startswith("Input #"):
            section, in_meta = "format", False
        elif s.startswith("Stream #"):
            section, in_meta = f"stream{len([k for k in out if k.startswith('stream')])}", False
        elif s.startswith("Chapter #") or s.startswith("Chapters:") or s.startswith("Duration:"):
            section = None if not s.startswith("Duration:") else section
            in_meta = False
        elif s == "Metadata:":
            in_meta = section is not None
            if in_meta:
                out.setdefault(section, {})
        elif in_meta and ":" in s and section is not None:
            k, v = s.split(":", 1)
            out[section][k.strip()] = v.strip()
    return out
