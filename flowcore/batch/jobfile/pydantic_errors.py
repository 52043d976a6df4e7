"""Pydantic's validation errors as JobErrors at the file's line and column: its locations (which
carry union tags and model names) are mapped onto data paths of the loaded document, then onto the
marks the loader recorded, with 'did you mean' hints for unknown keys.
"""

from __future__ import annotations

import difflib
import types
import typing
from pathlib import Path
from typing import Annotated, Any, Union

from pydantic import BaseModel, ValidationError

from flowcore.base.errors import JobError
from flowcore.batch.jobfile.marks import Mark, SourceMap, job_error
from flowcore.batch.jobfile.schema import TASK_KINDS, TASK_MODELS, JobFile


def fmt_loc(loc: tuple) -> str:
    out = ""
    for p in loc:
        out += f"[{p}]" if isinstance(p, int) else (("." if out else "") + str(p))
    return out or "(top level)"


def _unwrap(tp):
    """Strip Annotated/Optional down to the interesting type(s)."""
    while True:
        origin = typing.get_origin(tp)
        if origin is Annotated:
            tp = typing.get_args(tp)[0]
            continue
        if origin in (Union, types.UnionType):
            args = [a for a in typing.get_args(tp) if a is not type(None)]
            if len(args) == 1:
                tp = args[0]
                continue
        return tp


def model_for(loc: tuple) -> type[BaseModel] | None:
    """The pydantic model whose field `loc[-1]` is (best effort, for 'did you mean' hints)."""
    cur: Any = JobFile
    for part in loc[:-1]:
        cur = _unwrap(cur)
        if isinstance(cur, type) and issubclass(cur, BaseModel):
            if isinstance(part, str) and part in cur.model_fields:
                cur = cur.model_fields[part].annotation
                continue
            return None
        origin = typing.get_origin(cur)
        args = typing.get_args(cur)
        if origin is list and isinstance(part, int):
            cur = args[0]
            inner = _unwrap(cur)
            if typing.get_origin(inner) is Union:
                cur = inner
            continue
        if origin is Union and isinstance(part, str):
            match = [a for a in args if isinstance(a, type) and issubclass(a, BaseModel)
                     and (part == a.__name__ or TASK_MODELS.get(part) is a)]
            if match:
                cur = match[0]
                continue
            return None
        return None
    cur = _unwrap(cur)
    return cur if isinstance(cur, type) and issubclass(cur, BaseModel) else None


def data_path(data: Any, loc: tuple) -> tuple:
    """Map a pydantic loc onto the data: drop union tags/model names that are not data keys."""
    out: list = []
    cur = data
    for part in loc:
        if isinstance(cur, dict) and isinstance(part, str) and part in cur:
            out.append(part)
            cur = cur[part]
        elif isinstance(cur, list) and isinstance(part, int) and 0 <= part < len(cur):
            out.append(part)
            cur = cur[part]
        elif isinstance(cur, dict) and isinstance(part, str) and part == loc[-1]:
            out.append(part)  # a missing or unknown key: keep it for the message
            break
    return tuple(out)


def pydantic_error(smap: SourceMap, file: Path, data: Any, exc: ValidationError, prefix: tuple = (),
                   remap=None) -> JobError:
    """One JobError for a pydantic ValidationError of `data` (the loaded document): the first problem at
    its line and column, up to five more listed below it. `prefix` is prepended to pydantic's
    locations (a task validated alone); `remap` moves a location (a swept value to its sweep list)."""
    lines: list[str] = []
    first: tuple[Mark | None, str] | None = None
    errors = exc.errors(include_url=False)
    for e in errors[:6]:
        loc = prefix + tuple(e["loc"])
        if remap:
            loc = remap(loc)
        dpath = data_path(data, loc)
        where = fmt_loc(dpath)
        etype = e["type"]
        if etype == "extra_forbidden":
            key = dpath[-1] if dpath else "?"
            model = model_for(loc)
            allowed = sorted(model.model_fields) if model else []
            hint = difflib.get_close_matches(str(key), allowed, n=1)
            msg = f"unknown key '{key}'" + (f" (did you mean '{hint[0]}'?)" if hint else "")
            if allowed:
                msg += f"; expected one of: {', '.join(allowed)}"
            mark = smap.key(dpath)
        elif etype == "missing":
            parent = dpath[:-1] if dpath and dpath[-1] == loc[-1] else dpath
            msg = f"missing required key '{loc[-1]}' in {fmt_loc(parent)}"
            where = ""
            mark = smap.value(parent)
        elif etype in ("union_tag_invalid", "union_tag_not_found"):
            msg = (f"{where}: 'kind' must be one of {', '.join(TASK_KINDS)}"
                   + (f" (got {e['ctx'].get('tag')!r})" if etype == "union_tag_invalid" else " (missing)"))
            where = ""
            mark = smap.value(dpath + ("kind",))
        else:
            text = e["msg"]
            if text.startswith("Value error, "):
                text = text[len("Value error, "):]
            got = e.get("input")
            if etype not in ("value_error",) and not isinstance(got, (dict, list)):
                text += f" (got {got!r})"
            msg = f"{where}: {text}" if where else text
            where = ""
            mark = smap.value(dpath)
        if where:
            msg = f"{where}: {msg}"
        if first is None:
            first = (mark, msg)
        loc_txt = f"line {mark.line}, column {mark.column}: " if mark else ""
        lines.append(loc_txt + msg)
    assert first is not None
    message = first[1]
    if len(errors) > 1:
        more = "\n  ".join(lines[1:])
        message += f"\n  {len(errors) - 1} more problem(s):\n  {more}"
    return job_error(message, file, first[0])
