"""Building one supplementary video from its sections: each section encoded to its own MP4 and cached
by content (its text, layout, clips' hashes, encoder parameters, code version), the size budget met
by choosing the rate, and the file joined by stream copy with chapters; then the WebVTT files, the
poster and the contact sheet.

Rate (`max_mb`): the budget gives an average rate for the video's length; one pass encodes each
section at CRF `CRF` capped at that rate (VBV), so easy sections (cards, still backgrounds) stay far
below it. If the sections' sizes then miss the budget, every section is encoded again with two
passes at an average bitrate chosen from the miss (x264's stats file), which hits its average within
a few per cent. The rate is snapped down to a ladder of 2^(1/16) steps so that small changes of the
video's length do not change it (and invalidate every cached section).

Knows nothing of flowcore: the caller passes sections (renderer.video_compose.Section) and, per
cell, the clip file to show (ClipRef).
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from renderer.errors import RenderInputError
from renderer.video_compose import Section, contact_sheet, layout_of, section_frames
from renderer.video_compose_encode import EncodeParams, concat_sections, encode_section
from renderer.video_compose_media import ClipSource, close_sources, write_png, write_vtt

CRF = 20                 # one-pass quality (x264 CRF; 18-23 is "visually lossless" to "good")
BUDGET_FILL = 0.97       # the rate aims at this share of max_mb (container, chapters, misses)
TWO_PASS_AIM = 0.95      # two-pass aims at this share of the rate that fits
LADDER = 16              # rate steps per doubling
MIN_KBPS = 16


@dataclass
class ClipRef:
    """A clip shown in a cell: its file, content hash (cache key) and length (frames at its fps)."""

    path: str
    sha256: str
    n_frames: int
    fps: float


@dataclass
class SectionJob:
    section: Section
    clips: list[ClipRef | None] = field(default_factory=list)  # one per cell (grid sections)
    title: str = ""       # chapter title
    caption: str = ""     # the WebVTT cue's second line


@dataclass
class VideoJob:
    id: str
    width: int
    height: int
    fps: float
    max_mb: float
    anonymous: bool
    title: str | None
    sections: list[SectionJob]


def _sha(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str).encode()).hexdigest()


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def ladder_kbps(kbps: float) -> int:
    """The largest rate of the ladder 2^(k/LADDER) kbit/s not above `kbps` (at least MIN_KBPS)."""
    if kbps <= MIN_KBPS:
        return MIN_KBPS
    k = math.floor(math.log2(kbps) * LADDER + 1e-9)
    return max(MIN_KBPS, int(2 ** (k / LADDER)))


def budget_kbps(max_mb: float, seconds: float, n_frames: int) -> float:
    """The average rate (kbit/s) that fills `max_mb` (10^6 bytes) less the container's share."""
    overhead = container_overhead(n_frames)
    return max(1.0, (max_mb * 1e6 * BUDGET_FILL - overhead) * 8 / max(seconds, 1e-3) / 1000)


def container_overhead(n_frames: int) -> int:
    """Bytes the MP4 adds to the sections' video data: headers, the chapter track and per-frame
    sample tables (~24 bytes a frame in moov)."""
    return 8192 + 24 * n_frames


def video_code() -> str:
    """Hash of the code that makes a video's pixels and bytes (these modules and the text drawing):
    part of every section's key, so a change of layout or encoding re-encodes."""
    here = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for name in ("video_compose.py", "video_compose_encode.py", "video_compose_media.py", "video_compose_build.py",
                 "text.py"):
        h.update(name.encode() + b"\0" + (here / name).read_bytes())
    try:  # the encoder's build (its name holds its version)
        from renderer.encode import ffmpeg_exe

        h.update(Path(ffmpeg_exe()).name.encode())
    except Exception:  # noqa: BLE001 - no ffmpeg: encoding fails later with its own message
        pass
    return h.hexdigest()[:16]


def section_key(s: SectionJob, p: EncodeParams, code: str) -> str:
    return _sha({"section": asdict(s.section), "clips": [None if c is None else [c.sha256, c.n_frames, c.fps]
                                                         for c in s.clips], "params": p.to_dict(), "code": code})[:20]


def _frames(s: SectionJob, still: dict) -> Iterator[np.ndarray]:
    """The section's frames; the middle one is kept in `still['img']` (contact sheet, poster)."""
    sec = s.section
    sources: list = []
    if sec.kind == "grid":
        lay = layout_of(sec)
        sources = [None if c is None else ClipSource(c.path, lay.cell_w, lay.cell_h, sec.fps,
                                                      max(1, round(c.n_frames * sec.fps / c.fps))) for c in s.clips]
    mid = sec.n_frames // 2
    try:
        for k, f in enumerate(section_frames(sec, sources)):
            if k == mid:
                still["img"] = f.copy()
            yield f
    finally:
        close_sources(sources)


class SectionCache:
    """Section MP4s and their stills in one folder, named by key; counts what it encoded."""

    def __init__(self, folder: Path, code: str):
        self.dir = folder
        self.code = code
        self.encoded: list[str] = []
        self.reused: list[str] = []
        self.seconds = 0.0

    def get(self, s: SectionJob, p: EncodeParams) -> tuple[str, Path, Path]:
        key = section_key(s, p, self.code)
        mp4, png = self.dir / f"{key}.mp4", self.dir / f"{key}.png"
        if mp4.is_file() and png.is_file():
            self.reused.append(key)
            return key, mp4, png
        t0 = time.perf_counter()
        still: dict = {}
        n = encode_section(lambda: _frames(s, still), mp4, p)
        if n != s.section.n_frames:
            mp4.unlink(missing_ok=True)
            raise RenderInputError(f"section '{s.title}': encoded {n} frames, expected {s.section.n_frames}")
        write_png(png, still.get("img", np.zeros((p.height, p.width, 3), np.uint8)))
        self.encoded.append(key)
        self.seconds += time.perf_counter() - t0
        return key, mp4, png


def _encode_all(v: VideoJob, cache: SectionCache, p: EncodeParams) -> list[tuple[str, Path, Path]]:
    return [cache.get(s, p) for s in v.sections]


def build_video(v: VideoJob, out_dir: Path, sections_dir: Path, code: str = "", old: dict | None = None) -> dict:
    """Build `out_dir/<id>.mp4` with its side files; returns the record for run.json. `old`: the
    previous record (its final key: the file is joined again only when a section changed); `code`:
    anything else the caller wants in the section keys (clips enter by their hashes, this code by
    `video_code`)."""
    if not v.sections:
        raise RenderInputError(f"video '{v.id}' has no sections")
    for s in v.sections:
        if (s.section.width, s.section.height, s.section.fps) != (v.width, v.height, v.fps):
            raise RenderInputError(f"video '{v.id}': a section is {s.section.width}x{s.section.height} at "
                                   f"{s.section.fps} fps, the video {v.width}x{v.height} at {v.fps}")
    t0 = time.perf_counter()
    n_frames = sum(s.section.n_frames for s in v.sections)
    seconds = n_frames / v.fps
    budget = v.max_mb * 1e6
    target = budget_kbps(v.max_mb, seconds, n_frames)
    cache = SectionCache(sections_dir, f"{code}:{video_code()}")
    p = EncodeParams(v.width, v.height, v.fps, crf=CRF, maxrate_kbps=ladder_kbps(target))
    parts = _encode_all(v, cache, p)
    pass1 = [k for k, _, _ in parts]
    size = sum(mp4.stat().st_size for _, mp4, _ in parts) + container_overhead(n_frames)
    tries = 0
    while size > budget * BUDGET_FILL and tries < 3:  # one pass missed: two passes at a rate from the miss
        rate = p.bitrate_kbps or target
        aim = rate * min(1.0, budget * BUDGET_FILL / size) * TWO_PASS_AIM
        p = EncodeParams(v.width, v.height, v.fps, crf=None, bitrate_kbps=ladder_kbps(aim))
        parts = _encode_all(v, cache, p)
        size = sum(mp4.stat().st_size for _, mp4, _ in parts) + container_overhead(n_frames)
        tries += 1
    chapters, cues, t = [], [], 0.0
    for s in v.sections:
        d = s.section.n_frames / v.fps
        chapters.append((s.title, t, t + d))
        cues.append((t, t + d, s.title + ("\n" + s.caption if s.caption else "")))
        t += d
    final_key = _sha({"parts": [k for k, _, _ in parts], "chapters": chapters, "anonymous": v.anonymous,
                      "title": None if v.anonymous else v.title})[:20]
    out_dir.mkdir(parents=True, exist_ok=True)
    mp4 = out_dir / f"{v.id}.mp4"
    joined = not (old and old.get("final_key") == final_key and mp4.is_file()
                  and old.get("sha256") == file_sha256(mp4))
    if joined:
        concat_sections([m for _, m, _ in parts], mp4, chapters, title=v.title, anonymous=v.anonymous)
    write_vtt(out_dir / f"{v.id}.vtt", cues)
    write_vtt(out_dir / f"{v.id}.chapters.vtt", [(a, b, name) for name, a, b in chapters])
    stills = [np.asarray(_load_png(png)) for _, _, png in parts]
    poster_i = next((i for i, s in enumerate(v.sections) if s.section.kind == "grid"), 0)
    write_png(out_dir / f"{v.id}.poster.png", stills[poster_i])
    sheet = contact_sheet([(img, f"{i + 1}  {_mmss(c[1])}  {c[0]}") for i, (img, c) in enumerate(zip(stills, chapters))])
    write_png(out_dir / f"{v.id}.contact.png", sheet)
    achieved = mp4.stat().st_size
    made = set(cache.encoded)
    changed = [i for i, (k, _, _) in enumerate(parts) if k in made or (pass1[i] in made)]
    return {
        "id": v.id, "file": mp4.name, "size": [v.width, v.height], "fps": v.fps, "frames": n_frames,
        "seconds": round(seconds, 4), "max_mb": v.max_mb, "bytes": achieved, "mb": round(achieved / 1e6, 4),
        "kbps": round(achieved * 8 / seconds / 1000, 1), "within_budget": achieved <= budget,
        "rate": {"mode": "two-pass" if p.passes == 2 else "crf+cap", "crf": p.crf, "maxrate_kbps": p.maxrate_kbps,
                 "bitrate_kbps": p.bitrate_kbps, "budget_kbps": round(target, 1)},
        "anonymous": v.anonymous, "final_key": final_key, "sha256": file_sha256(mp4), "joined": joined,
        "sections": [{"title": c[0], "start": round(c[1], 4), "seconds": round(c[2] - c[1], 4), "key": k,
                      "file": m.name} for c, (k, m, _) in zip(chapters, parts)],
        "encoded": len(changed), "encoded_sections": changed, "reused": len(parts) - len(changed),
        "pass1_keys": pass1 if p.passes == 2 else [],
        "encode_s": round(cache.seconds, 3), "build_s": round(time.perf_counter() - t0, 3),
        "vtt": f"{v.id}.vtt", "chapters_vtt": f"{v.id}.chapters.vtt", "poster": f"{v.id}.poster.png",
        "contact_sheet": f"{v.id}.contact.png",
    }


def prune_sections(sections_dir: Path, keep: set[str]) -> int:
    """Remove cached section files whose key no video refers to; returns how many went."""
    n = 0
    if sections_dir.is_dir():
        for f in sections_dir.iterdir():
            if f.suffix in (".mp4", ".png") and f.stem not in keep and not f.name.startswith("."):
                f.unlink()
                n += 1
    return n


def _load_png(path: Path):
    from PIL import Image

    with Image.open(path) as im:
        return im.convert("RGB").copy()


def _mmss(t: float) -> str:
    m, s = divmod(t, 60.0)
    return f"{int(m):02d}:{s:04.1f}"


def sections_in(records: Sequence[dict]) -> set[str]:
    """Every section key the records refer to (with the one-pass keys of two-pass videos: the next
    build tries one pass first, so keeping them keeps a one-caption change to one section)."""
    return {s["key"] for r in records for s in r.get("sections", [])} | {k for r in records for k in r.get("pass1_keys", [])}
