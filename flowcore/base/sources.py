"""Content hashes of exactly the code a result depends on (the cache keys of the runner).

Why: a cached motion must be recomputed when code that shapes it changes, and only then. Hashing a
whole package meant that editing an evaluation or a test helper voided every cached motion and video.
Here the dependency set is the static import closure of the modules that produce the result (every
`import` and `from ... import` in their source, lazy imports inside functions included), read by
a line scan without importing anything, plus the data files those modules read.
"""

from __future__ import annotations

import hashlib
import re
from functools import lru_cache
from pathlib import Path
from typing import Iterable, Sequence

PACKAGES = ("flowcore", "renderer")  # what a closure follows; everything else is a third-party dependency
ROOT = Path(__file__).resolve().parents[2]  # the directory holding flowcore/ and renderer/


def module_path(name: str, root: Path = ROOT) -> Path | None:
    """The source file of a dotted module name under `root` (a package's __init__.py), or None."""
    base = root.joinpath(*name.split("."))
    for p in (base.with_suffix(".py"), base / "__init__.py"):
        if p.is_file():
            return p
    return None


def _direct_imports(path: Path, root: Path) -> tuple[str, ...]:
    st = path.stat()
    return _parse_imports(path, root, st.st_mtime_ns, st.st_size)


# `import a.b as c, d` and `from a.b import (c, d as e)` at the start of a line (lazy imports inside
# functions included). A scan, not ast.parse: parsing every module of the closure cost ~0.8 s of each
# `flowreel run` (and of every Slurm member's start). A docstring line that reads like an import
# only adds a dependency, which can void a cache entry but never keeps a stale one (tests/test_sources.py
# checks the scan against ast on every module).
_IMPORT_RE = re.compile(r"^[ \t]*(?:from[ \t]+([A-Za-z_][\w.]*)[ \t]+import[ \t]+(\([^)]*\)|[^\n#;]*)"
                        r"|import[ \t]+([A-Za-z_][\w., \t]*))", re.M)


def _names(text: str) -> list[str]:
    return [n.split()[0] for n in re.split(r"[,\n]", text.strip("() \t\n\\")) if n.strip() and n.split()[0] != "\\"]


@lru_cache(maxsize=None)
def _parse_imports(path: Path, root: Path, mtime_ns: int, size: int) -> tuple[str, ...]:
    """(mtime, size) are part of the cache key: an edited file is read again."""
    found: set[str] = set()
    for m in _IMPORT_RE.finditer(path.read_text(encoding="utf-8")):
        module, names, plain = m.groups()
        if plain is not None:
            found |= set(_names(plain))
        elif module.split(".")[0] in PACKAGES:
            for a in _names(names):  # `from pkg import mod` depends on pkg.mod when that is a module
                sub = f"{module}.{a}"
                found.add(sub if module_path(sub, root) is not None else module)
    return tuple(sorted(m for m in found if m.split(".")[0] in PACKAGES))


def import_closure(modules: Iterable[str], root: Path = ROOT) -> list[Path]:
    """Source files of `modules` and of everything they import inside PACKAGES, transitively
    (parent packages' __init__.py included: importing a.b runs a/__init__.py)."""
    seen: dict[str, Path] = {}
    todo = list(modules)
    while todo:
        name = todo.pop()
        parts = name.split(".")
        for k in range(1, len(parts) + 1):
            sub = ".".join(parts[:k])
            if sub in seen:
                continue
            p = module_path(sub, root)
            if p is None:
                continue
            seen[sub] = p
            todo.extend(_direct_imports(p, root))
    return sorted(set(seen.values()))


def code_hash(modules: Sequence[str], data: Sequence[str] = (), root: Path = ROOT) -> str:
    """16 hex digits over the import closure of `modules` and the files matching the `data` globs
    (relative to `root`): paths and bytes, so a moved or renamed file changes it too."""
    files = set(import_closure(modules, root))
    for pattern in data:
        files |= {p for p in root.glob(pattern) if p.is_file()}
    h = hashlib.sha256()
    for f in sorted(files):
        h.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()[:16]
