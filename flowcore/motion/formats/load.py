"""Reading and writing through the registry: format detection, position-only clips -> Motion (IK
fit), one `Loaded` per member. What every caller (render, convert, jobs) uses."""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from flowcore.base.errors import InputError, InputWarning
from flowcore.motion.formats.registry import (Format, Member, ReadOptions, detect, formats, formats_for_suffix,
                                              get_format, suffix_of)

#: Above this mean joint error (mm) of the rotation fit, an InputWarning says so (issue 22: 1 cm).
FIT_WARN_MM = 10.0
#: Formats whose motions keep their stored meta untouched (round trips of flowreel's own files).
NATIVE = ("flowreel-npz", "bvh")


@dataclass
class Loaded:
    """One motion read from a file: `motion` (a flowcore Motion, rotations fitted for position-only
    formats), `name` ("" or the member name), `prompt`, `format` (registry name), `extra` (format data
    such as SMPL vertices), `fit` ({"mean_mm", "max_mm"} for fitted clips, else None)."""

    motion: Any
    name: str = ""
    prompt: str | None = None
    format: str = ""
    extra: dict = field(default_factory=dict)
    fit: dict | None = None


def _check_file(path: Path) -> None:
    if not path.exists():
        raise InputError("motion file not found", path)
    if not path.is_file():
        what = "a folder" if path.is_dir() else "not a regular file (a FIFO or device?)"
        raise InputError(f"is {what}; expected a motion file", path)


def choose_format(path: Path, format: str = "auto") -> Format:
    """The registry format for reading `path`: `format` if named, else detected from content among the
    formats claiming its suffix (all formats for an unknown suffix). A shape-based guess warns."""
    if format != "auto":
        return get_format(format, path)
    suffix = suffix_of(path)
    pool = formats_for_suffix(suffix)
    if not pool:
        readable = sorted({s for f in formats().values() if f.read for s in f.suffixes})
        raise InputError(f"unsupported motion file type {suffix!r}; expected one of {', '.join(readable)}", path)
    try:
        fmt, guess = detect(path, pool)
    except InputError:
        if pool[0].name in NATIVE:  # unrecognised .npz / .bvh: the native reader says what is wrong with it
            return pool[0]
        raise
    if guess.score < 1.0:
        warnings.warn(InputWarning(f"{path}: read as {fmt.name} ({guess.reason}); pass --format (job key "
                                   f"`format`) to choose another"), stacklevel=3)
    return fmt


def read_motions(path: str | Path, format: str = "auto", options: ReadOptions | None = None) -> list[Loaded]:
    """Every motion in `path` as a Motion (see Loaded). InputError (naming the file, what was found and
    what was expected) for unusable files; an InputWarning for guessed formats and fits above 1 cm."""
    path = Path(path)
    if format == "auto" and not formats_for_suffix(suffix_of(path)):
        choose_format(path, format)  # "unsupported motion file type", even for a missing file
    _check_file(path)
    opt = options or ReadOptions()
    fmt = choose_format(path, format)
    members = fmt.read(path, opt)  # type: ignore[misc]
    if not members:
        raise InputError(f"holds no motion (read as {fmt.name}); expected at least one", path)
    return [_to_loaded(m, fmt, path) for m in members]


def file_members(path: str | Path, format: str = "auto") -> list[tuple[str, str | None]]:
    """(name, text) of each motion of a multi-motion file (an MDM results.npy), without fitting them:
    what a job's import of the whole file expands into. [] for every other format (one motion per
    file; nothing is read beyond the format's detection)."""
    path = Path(path)
    if suffix_of(path) != ".npy" or not path.is_file():
        return []
    fmt = choose_format(path, format)
    if fmt.name != "mdm":
        return []
    return [(m.name, m.prompt) for m in fmt.read(path, ReadOptions())]  # type: ignore[misc]


def read_motion(path: str | Path, format: str = "auto", options: ReadOptions | None = None,
                member: int | str | None = None) -> Loaded:
    """The one motion of `path` (or member `member`, an index or name, of a multi-motion file)."""
    items = read_motions(path, format, options)
    if member is None:
        if len(items) > 1:
            raise InputError(f"holds {len(items)} motions ({', '.join(i.name for i in items[:6])}...); "
                             "expected one here: render them all, convert them into a folder (flowreel convert FILE "
                             "DIR/) or pick one with the job key `member`", path)
        return items[0]
    if isinstance(member, int) or (isinstance(member, str) and member.isdigit()):
        k = int(member)
        if not 0 <= k < len(items):
            raise InputError(f"member {k} does not exist; the file holds {len(items)} (0..{len(items) - 1})", path)
        return items[k]
    for it in items:
        if it.name == member:
            return it
    raise InputError(f"no member named {member!r}; it holds {[i.name for i in items][:12]}", path)


def _to_loaded(m: Member, fmt: Format, path: Path) -> Loaded:
    fit = None
    if m.motion is not None:
        motion = m.motion
    elif m.joints is not None:
        from flowcore.motion.ikfit import fit_clip

        motion, fit = fit_clip(m.joints, path)
        if fit["mean_mm"] > FIT_WARN_MM:
            warnings.warn(InputWarning(
                f"{path}{'[' + m.name + ']' if m.name else ''}: fitted rotations reproduce the joints with "
                f"{fit['mean_mm']:.1f} mm mean error (max {fit['max_mm']:.1f} mm), above {FIT_WARN_MM:g} mm: the "
                "bone lengths change over the clip"), stacklevel=3)
    else:
        raise InputError(f"format {fmt.name} returned an empty member", path)
    if fmt.name in NATIVE and not (m.name or m.prompt or m.meta):
        return Loaded(motion, m.name, m.prompt, fmt.name, m.extra, fit)  # flowreel's own files: meta as stored
    meta = dict(motion.meta)
    meta.setdefault("source", str(path))
    meta["format"] = fmt.name
    if m.name:
        meta["member"] = m.name
    if m.prompt:
        meta["prompt"] = m.prompt
    if fit is not None:
        meta["fit_error_mm"] = fit
    meta.update(m.meta)
    motion.meta = meta
    return Loaded(motion, m.name, m.prompt, fmt.name, m.extra, fit)


def writer_for(path: str | Path, format: str = "auto") -> Format:
    """The format writing `path`: `format` if named, else the first registered writer of its suffix."""
    if format != "auto":
        fmt = get_format(format, path)
        if fmt.write is None:
            raise InputError(f"format {fmt.name} cannot be written; writable: "
                             f"{', '.join(sorted(n for n, f in formats().items() if f.write))}", path)
        return fmt
    suffix = suffix_of(path)
    pool = formats_for_suffix(suffix, writing=True)
    if not pool:
        writable = sorted({s for f in formats().values() if f.write for s in f.suffixes})
        raise InputError(f"unsupported output type {suffix!r}; expected one of {', '.join(writable)} "
                         "(or name the format)", path)
    return pool[0]


def write_motion(motion: Any, path: str | Path, format: str = "auto", **options: Any) -> dict:
    """Write `motion` as `format` (default: by suffix; ".npy" = HumanML3D joints). Options by format:
    `order` and `units` ("cm"/"m") for BVH. Atomic. Returns {"format", "path", ...format facts}."""
    path = Path(path)
    fmt = writer_for(path, format)
    if path.exists() and not path.is_file():
        raise InputError("output exists and is not a regular file", path)
    if path.parent and not path.parent.exists():
        os.makedirs(path.parent, exist_ok=True)
    info = fmt.write(motion, path, options)  # type: ignore[misc]
    return {"format": fmt.name, "path": str(path), **(info or {})}


def read_options(mapping: Mapping[str, Any] | None = None, **kw: Any) -> ReadOptions:
    """A ReadOptions from job keys / CLI values (unknown keys ignored)."""
    d = dict(mapping or {})
    d.update(kw)
    fields = ReadOptions.__dataclass_fields__
    return ReadOptions(**{k: v for k, v in d.items() if k in fields and v is not None})
