"""The YAML loader of job files, with line marks: safe, bounded parsing into plain data plus the
start mark (line, column) of every value and key, and JobErrors that read `file:line:col: message`.

Why by hand: a job file is hand-written, so every problem must name its place. YAML is composed into
nodes by libyaml's C parser with PyYAML's composer (bounded: at most MAX_YAML_NODES nodes and
MAX_YAML_DEPTH levels; control characters are refused first), converted to plain data by hand (only
null/bool/int/float/str scalars, plain mappings and sequences are allowed: no tag constructs an
object) while recording each node's start mark. The schema (flowcore.batch.jobfile.schema) and the
resolver map their errors back to those marks.
"""

from __future__ import annotations

import math
import os
import re
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from flowcore.base.errors import InputError, JobError

MAX_JOB_BYTES = 4 * 1024 * 1024
MAX_YAML_NODES = 100_000
#: Deepest nesting of lists/mappings (the schema needs 6; the composer is recursive).
MAX_YAML_DEPTH = 64


# --------------------------------------------------------------------------------------------------
# Errors with line and column
# --------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Mark:
    """A 1-based line/column in a job file."""

    line: int
    column: int


def job_error(message: str, file: str | Path | None, mark: Mark | None = None) -> JobError:
    """A JobError whose text reads `file:line:col: message` (the column is kept on `.column`)."""
    exc = JobError(message, file, mark.line if mark else None)
    exc.column = mark.column if mark else None  # type: ignore[attr-defined]
    if file is not None and mark is not None:
        exc.args = (f"{file}:{mark.line}:{mark.column}: {message}",)
    return exc


# --------------------------------------------------------------------------------------------------
# Safe YAML with marks
# --------------------------------------------------------------------------------------------------

class _TooManyNodes(Exception):
    def __init__(self, mark, message: str):
        self.mark = mark
        self.message = message


if getattr(yaml, "__with_libyaml__", False):
    from yaml._yaml import CParser as _CParser

    class _Base(yaml.composer.Composer, _CParser, yaml.constructor.SafeConstructor, yaml.resolver.Resolver):
        """libyaml's C scanner and parser (about 10x faster than PyYAML's pure-Python one on a large
        file), with PyYAML's Python composer, so that nesting depth is bounded by Python's recursion
        limit (a RecursionError, reported) instead of the C stack, and nodes can be counted."""

        def __init__(self, stream):
            _CParser.__init__(self, stream)
            yaml.composer.Composer.__init__(self)
            yaml.constructor.SafeConstructor.__init__(self)
            yaml.resolver.Resolver.__init__(self)
else:  # pragma: no cover - PyYAML without libyaml
    _Base = yaml.SafeLoader


class _MarkLoader(_Base):
    """Composes nodes only; constructing is done by `_to_data` with an allow-list of tags. Stops
    composing after MAX_YAML_NODES nodes (time and memory grow with them)."""

    _composed = 0
    _depth = 0

    def compose_node(self, parent, index):
        self._composed += 1
        if self._composed > MAX_YAML_NODES:
            raise _TooManyNodes(self.peek_event().start_mark, f"document too large: more than {MAX_YAML_NODES} values")
        if self._depth >= MAX_YAML_DEPTH:
            raise _TooManyNodes(self.peek_event().start_mark, f"nested more than {MAX_YAML_DEPTH} levels deep; "
                                "job files need a few levels")
        self._depth += 1
        try:
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1


_TAG = "tag:yaml.org,2002:"
_SCALAR_TAGS = {_TAG + t for t in ("null", "bool", "int", "float", "str")}


class SourceMap:
    """Start marks of every value (and every mapping key) of a loaded document, by data path."""

    def __init__(self) -> None:
        self.values: dict[tuple, Mark] = {}
        self.keys: dict[tuple, Mark] = {}

    def value(self, path: tuple) -> Mark | None:
        """Mark of the value at `path`, else of the nearest enclosing value that exists."""
        for n in range(len(path), -1, -1):
            if path[:n] in self.values:
                return self.values[path[:n]]
        return None

    def key(self, path: tuple) -> Mark | None:
        """Mark of the mapping key at `path` (falls back to the value mark)."""
        return self.keys.get(path) or self.value(path)


def _mark(node: yaml.Node) -> Mark:
    return Mark(node.start_mark.line + 1, node.start_mark.column + 1)


def load_yaml(text: str, file: str | Path | None = None) -> tuple[Any, SourceMap]:
    """Parse one YAML document safely into plain data plus a SourceMap.

    Rejects: tags other than null/bool/int/float/str/map/seq (so `!!python/object` and friends are
    errors, not objects), duplicate keys, non-text keys, recursive aliases and alias bombs.
    Merge keys (`<<: *defaults`) are allowed. Timestamps stay text.
    """
    bad = _UNPRINTABLE_RE.search(text)
    if bad is not None:  # yaml's reader would raise a ReaderError without a line
        line = text.count("\n", 0, bad.start()) + 1
        col = bad.start() - (text.rfind("\n", 0, bad.start()) + 1) + 1
        raise job_error(f"control character {bad.group()!r} is not allowed in a job file (a NUL byte? "
                        "a binary file?); expected text", file, Mark(line, col))
    loader = _MarkLoader(text)
    try:
        try:
            node = loader.get_single_node()
        except RecursionError:
            raise job_error(f"nested too deeply (more than {MAX_YAML_DEPTH} levels expected at most)",
                            file) from None
        except _TooManyNodes as exc:
            raise job_error(exc.message, file, Mark(exc.mark.line + 1, exc.mark.column + 1)) from None
        except yaml.MarkedYAMLError as exc:
            m = exc.problem_mark or exc.context_mark
            mark = Mark(m.line + 1, m.column + 1) if m else None
            raise job_error(f"invalid YAML: {exc.problem or exc.context}", file, mark) from None
        except yaml.YAMLError as exc:
            raise job_error(f"invalid YAML: {exc}", file) from None
        smap = SourceMap()
        if node is None:
            return None, smap
        budget = [MAX_YAML_NODES]
        try:
            data = _to_data(loader, node, (), smap, file, budget, set())
        except RecursionError:
            raise job_error(f"nested too deeply (more than {MAX_YAML_DEPTH} levels expected at most)",
                            file) from None
        return data, smap
    finally:
        loader.dispose()


#: Characters YAML refuses (C0 controls but tab/newline/CR, DEL, C1 but NEL, surrogates, U+FFFE/F).
_UNPRINTABLE_RE = re.compile("[\x00-\x08\x0b\x0c\x0e-\x1f\x7f-\x84\x86-\x9f\ud800-\udfff\ufffe\uffff]")


def _to_data(loader, node, path, smap, file, budget, active) -> Any:
    if len(path) > MAX_YAML_DEPTH:
        raise job_error(f"nested more than {MAX_YAML_DEPTH} levels deep; job files need a few levels",
                        file, _mark(node))
    budget[0] -= 1
    if budget[0] < 0:
        raise job_error(f"document too large: more than {MAX_YAML_NODES} values after expanding aliases",
                        file, _mark(node))
    if id(node) in active:
        raise job_error("recursive alias: a value contains itself", file, _mark(node))
    smap.values[path] = _mark(node)
    if isinstance(node, yaml.MappingNode):
        if node.tag != _TAG + "map":
            raise job_error(f"tag '{node.tag}' is not allowed here; expected a plain mapping", file, _mark(node))
        try:
            loader.flatten_mapping(node)  # resolves `<<` merge keys
        except yaml.MarkedYAMLError as exc:
            raise job_error(f"invalid merge key: {exc.problem}", file, _mark(node)) from None
        active.add(id(node))
        out: dict[str, Any] = {}
        first: dict[str, Mark] = {}
        for knode, vnode in node.value:
            if not isinstance(knode, yaml.ScalarNode) or knode.tag not in _SCALAR_TAGS:
                raise job_error("mapping keys must be plain text", file, _mark(knode))
            key = loader.construct_object(knode)
            if not isinstance(key, str):
                raise job_error(f"key {knode.value!r} must be text (quote it: '{knode.value}')", file, _mark(knode))
            if key in out:
                m = first[key]
                raise job_error(f"duplicate key '{key}' (first given at line {m.line}, column {m.column})",
                                file, _mark(knode))
            first[key] = _mark(knode)
            smap.keys[path + (key,)] = _mark(knode)
            out[key] = _to_data(loader, vnode, path + (key,), smap, file, budget, active)
        active.discard(id(node))
        return out
    if isinstance(node, yaml.SequenceNode):
        if node.tag != _TAG + "seq":
            raise job_error(f"tag '{node.tag}' is not allowed here; expected a plain list", file, _mark(node))
        active.add(id(node))
        items = [_to_data(loader, v, path + (i,), smap, file, budget, active) for i, v in enumerate(node.value)]
        active.discard(id(node))
        return items
    # scalar
    if node.tag == _TAG + "timestamp":
        return node.value
    if node.tag not in _SCALAR_TAGS:
        raise job_error(f"tag '{node.tag}' is not allowed; job files hold only text, numbers, booleans, "
                        "null, lists and mappings", file, _mark(node))
    try:
        value = loader.construct_object(node)
    except yaml.YAMLError as exc:
        raise job_error(f"invalid value: {exc}", file, _mark(node)) from None
    if isinstance(value, float) and not math.isfinite(value):
        raise job_error(f"number must be finite, got {node.value}", file, _mark(node))
    return value


# --------------------------------------------------------------------------------------------------
# Reading the file
# --------------------------------------------------------------------------------------------------

def file_kind(st: os.stat_result) -> str:
    """What a non-regular file is, in words (for errors)."""
    m = st.st_mode
    if stat.S_ISDIR(m):
        return "a folder"
    if stat.S_ISFIFO(m):
        return "a named pipe (FIFO)"
    if stat.S_ISCHR(m):
        return "a character device"
    if stat.S_ISBLK(m):
        return "a block device"
    if stat.S_ISSOCK(m):
        return "a socket"
    return "not a regular file"


def read_limited(path: Path, limit: int, what: str, error=InputError) -> bytes:
    """The bytes of a regular file of at most `limit` bytes. The kind and size are checked before
    reading (a FIFO, /dev/zero or a folder is refused without opening it for reading), and at most
    limit + 1 bytes are read (a file that grows meanwhile cannot make us read more)."""
    try:
        st = path.stat()
    except FileNotFoundError:
        raise error(f"cannot read {what}: no such file", path) from None
    except OSError as exc:
        raise error(f"cannot read {what}: {exc.strerror or exc}", path) from None
    if not stat.S_ISREG(st.st_mode):
        raise error(f"{what} is {file_kind(st)}; expected a regular file", path)
    if st.st_size > limit:
        raise error(f"{what} is {st.st_size} bytes, larger than the {limit // 1024 // 1024} MiB limit", path)
    try:
        with open(path, "rb") as fh:
            raw = fh.read(limit + 1)
    except OSError as exc:
        raise error(f"cannot read {what}: {exc.strerror or exc}", path) from None
    if len(raw) > limit:
        raise error(f"{what} is larger than the {limit // 1024 // 1024} MiB limit", path)
    return raw
