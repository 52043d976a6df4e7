"""Atomic file writes: write a temporary file beside the target, fsync, then `os.replace`.

A reader (or a later run's cache check) therefore sees either the old file or the complete new one,
never a half-written file, even after kill -9. The temporary name starts with "." and ends with
".tmp" so that globbing for outputs never picks it up. Files get the usual mode (0666 & ~umask),
not mkstemp's 0600. (`renderer` keeps its own copy in renderer/report.py: it must not import flowcore.)
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import tempfile
from pathlib import Path
from typing import Any, BinaryIO, Callable, Iterator


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write(path: str | Path, write: Callable[[BinaryIO], Any]) -> None:
    """Call `write(fileobj)` on a temporary file and move it onto `path` when it succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="." + path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        os.chmod(tmp, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    atomic_write(path, lambda fh: fh.write(data))


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | Path, obj: Any, indent: int = 1, *, ensure_ascii: bool = False,
                      allow_nan: bool = False) -> None:
    """JSON (UTF-8, strict by default: NaN is an error) written atomically; non-JSON values go through
    str(). `ensure_ascii` / `allow_nan` as in json.dumps (the job runner's task.json and run.json keep
    json.dumps' own defaults, True / True, so their bytes do not change)."""
    atomic_write_text(path, json.dumps(obj, indent=indent, ensure_ascii=ensure_ascii, default=str,
                                       allow_nan=allow_nan) + "\n")


@contextlib.contextmanager
def atomic_output(path: str | Path, ext: str = "") -> Iterator[Path]:
    """For writers that need a file name rather than a file object (ffmpeg, a video writer): yields a
    temporary path beside `path` (".<stem>.<random>.tmp<ext>" with `ext`, so the writer sees the
    container's extension; ".<name>.<random>.tmp" without), which is moved onto `path` when the block
    ends without an exception and deleted otherwise."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    prefix = "." + (path.stem if ext else path.name) + "."
    fd, name = tempfile.mkstemp(prefix=prefix, suffix=".tmp" + ext, dir=path.parent)
    tmp = Path(name)
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        os.close(fd)
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


# ".<name>.<8 random chars>.tmp", optionally followed by an extension: the names atomic_write and
# renderer.encode (".<stem>.<random>.tmp.mp4", so ffmpeg sees the container) give their temporaries.
_TEMP_NAME = re.compile(r"^\..+\.[A-Za-z0-9_]{8}\.tmp(\.[A-Za-z0-9]+)?$")


def remove_stale_temps(folder: str | Path, recursive: bool = True) -> list[Path]:
    """Delete atomic-write temporaries left in `folder` by a process that was killed mid-write
    (kill -9, power loss: the `except` that normally unlinks them never ran). Call it only while
    holding the lock that makes this process the folder's one writer, or a live writer's temporary
    would vanish under it. Returns the removed paths."""
    root = Path(folder)
    if not root.is_dir():
        return []
    removed = []
    for p in (root.rglob(".*") if recursive else root.glob(".*")):
        if p.is_file() and not p.is_symlink() and _TEMP_NAME.match(p.name):
            try:
                p.unlink()
                removed.append(p)
            except FileNotFoundError:
                pass
    return removed
