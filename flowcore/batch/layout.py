"""A job's output folder: the paths of its outputs (`Layout`), the lock that makes a run its one
writer, and the checks and messages for a folder that cannot be written.

Output layout under `<out root>/<job output>/`:
    index.html, assets/, run.json                       pages and the run manifest (flowcore.batch.manifest)
    tasks/<id>/motion.npz|motion.bvh|metrics.json       a task's motion (flowcore.batch.execution)
    tasks/<id>/video.mp4|poster.png|filmstrip.png       its renders (flowcore.batch.rendering)
    tasks/<id>/task.json | error.txt                    its record, or why it failed
    compare/<id>.html, compare/<id>/, compare/plots/    comparison pages and their row renders (flowcore.batch.pages)
    study/<id>/                                         user-study packages (flowcore.batch.study)
    shards/run-<i>-of-<n>.json                          a shard's manifest
    .flowreel.lock, .flowreel.shard-<i>-of-<n>.lock     the run locks

The lock (`fcntl.flock`, released by the kernel even after kill -9) stops two runs writing one
output folder; shards take it shared plus their own shard lock exclusively.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import platform
from pathlib import Path
from typing import Iterator

from flowcore.base.errors import InputError, OutputError
from flowcore.batch.jobs import safe_output_path


class Layout:
    """Paths of a job's outputs (every one checked to stay inside the job's output folder)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)

    def _p(self, *parts: str) -> Path:
        return safe_output_path(self.root, *parts)

    def task_dir(self, tid: str) -> Path:
        return self._p("tasks", tid)

    def motion_npz(self, tid: str) -> Path:
        return self._p("tasks", tid, "motion.npz")

    def motion_bvh(self, tid: str) -> Path:
        return self._p("tasks", tid, "motion.bvh")

    def video(self, tid: str) -> Path:
        return self._p("tasks", tid, "video.mp4")

    def poster(self, tid: str) -> Path:
        return self._p("tasks", tid, "poster.png")

    def filmstrip(self, tid: str) -> Path:
        return self._p("tasks", tid, "filmstrip.png")

    def metrics(self, tid: str) -> Path:
        return self._p("tasks", tid, "metrics.json")

    def task_json(self, tid: str) -> Path:
        return self._p("tasks", tid, "task.json")

    def error_txt(self, tid: str) -> Path:
        return self._p("tasks", tid, "error.txt")

    @property
    def index(self) -> Path:
        return self._p("index.html")

    @property
    def assets(self) -> Path:
        return self._p("assets")

    def compare_page(self, cid: str) -> Path:
        return self._p("compare", f"{cid}.html")

    def compare_dir(self, cid: str) -> Path:
        """Row renders of a comparison (shared camera, page styling, row posters)."""
        return self._p("compare", cid)

    @property
    def plots(self) -> Path:
        return self._p("compare", "plots")

    def study_dir(self, sid: str) -> Path:
        return self._p("study", sid)

    @property
    def run_json(self) -> Path:
        return self._p("run.json")

    def shard_json(self, i: int, n: int) -> Path:
        return self._p("shards", f"run-{i}-of-{n}.json")

    @property
    def lock(self) -> Path:
        return self._p(".flowreel.lock")

    def shard_lock(self, i: int, n: int) -> Path:
        return self._p(f".flowreel.shard-{i}-of-{n}.lock")


@contextlib.contextmanager
def _flock(path: Path, shared: bool, what: str) -> Iterator[None]:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno not in (errno.EAGAIN, errno.EACCES):
                raise
            try:
                holder = os.pread(fd, 200, 0).decode("utf-8", "replace").strip()
            except OSError:
                holder = ""
            raise InputError(f"another flowreel run is writing {what}" + (f" ({holder})" if holder else "")
                             + "; wait for it to finish", path.parent) from None
        if not shared:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"pid {os.getpid()} on {platform.node()}".encode(), 0)
        yield
    finally:
        os.close(fd)  # releases the lock


@contextlib.contextmanager
def run_lock(layout: Layout, shard: tuple[int, int] | None = None) -> Iterator[None]:
    """Exclusive lock on the output folder; a shard holds it shared plus its own shard lock."""
    if shard is None:
        with _flock(layout.lock, False, str(layout.root)):
            yield
    else:
        with _flock(layout.lock, True, str(layout.root)), \
                _flock(layout.shard_lock(*shard), False, f"shard {shard[0]}/{shard[1]} of {layout.root}"):
            yield


def output_error(exc: OSError, where: Path, doing: str) -> OutputError:
    """An OSError met while writing outputs as one line naming the file (or folder) and the cause."""
    path = exc.filename or where
    reason = exc.strerror or str(exc)
    hint = {errno.ENOSPC: "; free some space and run again (finished tasks are kept)",
            errno.EROFS: "; choose a writable output root with --out-root",
            errno.EACCES: "; choose a writable output root with --out-root",
            errno.EPERM: "; choose a writable output root with --out-root",
            errno.EDQUOT: "; free some space and run again (finished tasks are kept)"}.get(exc.errno, "")
    return OutputError(f"cannot write ({doing}): {reason}{hint}", path)


#: errno values of a full or read-only disk: a task that meets one while writing fails, the run goes on
DISK_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EROFS)


def check_writable(root: Path) -> None:
    """Make the output folder (and parents) and check that a file can be created in it, so that a
    read-only or foreign folder is one clear error before any work (not a traceback at the lock)."""
    import tempfile

    try:
        root.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".flowreel-probe.", dir=root)
        os.close(fd)
        os.unlink(probe)
    except FileExistsError:
        raise OutputError("the output folder is a file (or a path through one); expected a folder", root) from None
    except OSError as exc:
        raise output_error(exc, root, "the output folder") from None
