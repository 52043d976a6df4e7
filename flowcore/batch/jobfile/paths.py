"""Paths named in a job file: `${data_root}` substitution, files relative to the job file (checked to
exist, be regular, readable and of the right kind by their first bytes), skeletons (default, preset,
T-pose BVH, character folder) and checkpoints. The resolver (flowcore.batch.jobfile.resolve) builds on
this; errors point at the value's line and column.

Paths in a job file are relative to the job file; `${data_root}` is replaced by the data root
(`--data-root`, else $FLOWREEL_DATA_ROOT, else `../shared/data` beside the repository).
"""

from __future__ import annotations

import difflib
import os
import re
from pathlib import Path

from flowcore.base.errors import JobError
from flowcore.batch.jobfile.marks import SourceMap, file_kind, job_error
from flowcore.batch.jobfile.plan import SkeletonRef
from flowcore.batch.jobfile.schema import MOTION_SUFFIXES


def skeleton_presets() -> tuple[str, ...]:
    """Preset names (bone-length scalings of the model's default skeleton) from their data file,
    flowcore/motion/topologies/presets.yaml, read by flowcore.motion.presets."""
    from flowcore.motion.presets import list_presets

    return tuple(list_presets())


_VAR_RE = re.compile(r"\$\{([^}]*)\}")


def _sniff(path: Path, head: bytes) -> str | None:
    """Whether the first bytes of a motion / checkpoint file fit its suffix; a problem in words, else
    None. Catches, at validation, a `.bvh` that is something else (a symlink to /etc/passwd) without
    quoting any of it."""
    name = path.name.lower()
    if not head:
        return "is empty"
    if name.endswith(".gz") or head[:2] == b"\x1f\x8b":
        return None if head[:2] == b"\x1f\x8b" else "is not gzip data"
    if name.endswith(".npz"):
        return None if head[:2] == b"PK" else "is not a .npz (zip) file"
    if name.endswith(".bvh"):
        text = head.lstrip(b"\xef\xbb\xbf \t\r\n")
        return None if text[:9].upper() == b"HIERARCHY" else "is not a BVH file (it does not begin with HIERARCHY)"
    return None


class PathResolver:
    """Resolves the paths of one job file; `smap` (set once the file is loaded) places errors."""

    def __init__(self, file: Path, data_root: Path):
        self.file = file
        self.dir = file.resolve().parent
        self.data_root = data_root
        self.smap = SourceMap()

    def err(self, message: str, path: tuple = (), key: bool = False) -> JobError:
        mark = self.smap.key(path) if key else self.smap.value(path)
        return job_error(message, self.file, mark)


    def subst(self, value: str, path: tuple) -> str:
        def rep(m: re.Match) -> str:
            if m.group(1) == "data_root":
                return str(self.data_root)
            raise self.err(f"unknown variable '${{{m.group(1)}}}'; the only variable is ${{data_root}}", path)
        return _VAR_RE.sub(rep, value)

    def file_path(self, value: str, path: tuple, what: str, suffixes: tuple[str, ...] | None = None,
                  directory: bool = False) -> Path:
        p = Path(self.subst(value, path)).expanduser()
        if not p.is_absolute():
            p = self.dir / p
        p = Path(os.path.normpath(p))
        if directory:
            if not p.is_dir():
                raise self.err(f"{what}: folder not found: {p}", path)
            if not os.access(p, os.R_OK | os.X_OK):
                raise self.err(f"{what}: folder is not readable: {p}", path)
            return p
        if suffixes and not p.name.lower().endswith(suffixes):
            raise self.err(f"{what}: expected a {' / '.join(suffixes)} file, got {value!r}", path)
        if not p.is_file():
            raise self.err(f"{what}: {self._not_a_file(p, value)}", path)
        try:
            with open(p, "rb") as fh:
                head = fh.read(64)
        except OSError as exc:
            raise self.err(f"{what}: cannot read {p}: {exc.strerror or exc}", path) from None
        if suffixes and set(suffixes) & set(MOTION_SUFFIXES + (".safetensors",)):
            problem = _sniff(p, head)
            if problem:
                link = f" ({p} is a symlink to {p.resolve()})" if p.is_symlink() else ""
                raise self.err(f"{what}: {p} {problem}{link}; its contents are not shown", path)
        return p

    def _not_a_file(self, p: Path, value: str) -> str:
        """Why `p` is not a usable file, in words: what it is, or that it is missing (with how to set
        the data root when the path is under it)."""
        try:
            st = p.stat()
        except OSError:
            st = None
        if st is not None:
            return f"{p} is {file_kind(st)}; expected a regular file"
        if p.is_symlink():
            return f"{p} is a broken symlink (to {os.readlink(p)})"
        return f"file not found: {p}" + self._root_hint(p, value)

    def _root_hint(self, p: Path, value: str) -> str:
        """For a missing path under the data root: which root was used and how to set it."""
        if "${data_root}" not in value and not p.is_relative_to(self.data_root):
            return ""
        return (f" (the data root is {self.data_root}" + ("" if self.data_root.is_dir() else ", which does not exist")
                + "; set it with --data-root or $FLOWREEL_DATA_ROOT)")

    def skeleton(self, value: str, path: tuple, what: str) -> SkeletonRef:
        if value == "default":
            return SkeletonRef("default", "default")
        presets = skeleton_presets()
        if value in presets:
            return SkeletonRef("preset", value)
        looks_like_path = "/" in value or "." in value or "$" in value or "\\" in value
        if not looks_like_path:
            hint = difflib.get_close_matches(value, ("default",) + presets, n=1)
            raise self.err(
                f"{what}: unknown skeleton {value!r}" + (f" (did you mean '{hint[0]}'?)" if hint else "")
                + f"; expected 'default', a preset ({', '.join(presets)}), a T-pose .bvh/.bvh.gz "
                "file or a character folder", path)
        p = Path(self.subst(value, path)).expanduser()
        p = Path(os.path.normpath(p if p.is_absolute() else self.dir / p))
        if p.is_dir():
            p = self.file_path(value, path, what, directory=True)
            tpose = None
            for cand in (p.parent / "tpose" / f"{p.name}.bvh.gz", p.parent / "tpose" / f"{p.name}.bvh",
                         p / "tpose.bvh.gz", p / "tpose.bvh"):
                if cand.is_file():
                    tpose = str(cand)
                    break
            if tpose is None and not any(p.glob("*.bvh*")):
                raise self.err(f"{what}: character folder {p} has no T-pose (../tpose/{p.name}.bvh.gz or "
                               "tpose.bvh[.gz]) and no .bvh files", path)
            return SkeletonRef("character", p.name, str(p), tpose)
        if not p.exists() and not p.name.lower().endswith((".bvh", ".bvh.gz")):
            raise self.err(f"{what}: character folder not found: {p}" + self._root_hint(p, value)
                           + "; expected a character folder or a T-pose .bvh/.bvh.gz file", path)
        f = self.file_path(value, path, what, suffixes=(".bvh", ".bvh.gz"))
        return SkeletonRef("bvh", f.name, str(f))


    def model_path(self, value: str, path: tuple) -> str:
        if value == "default":
            return "default"
        p = Path(self.subst(value, path)).expanduser()
        p = Path(os.path.normpath(p if p.is_absolute() else self.dir / p))
        if p.is_dir():
            if not (p / "model.safetensors").is_file():
                raise self.err(f"checkpoint folder {p} has no model.safetensors", path)
            return str(p)
        return str(self.file_path(value, path, "model", suffixes=(".safetensors",)))
