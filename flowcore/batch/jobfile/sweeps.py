"""Sweeps and samples: how one task of a job file becomes several. `samples: N` (seeds seed..seed+N-1)
and `sweep:` blocks (the cartesian product of the listed values) give derived ids such as
`edit-sad__tau_min-0.1__sample-1` (stable: they name cache entries and output files).
"""

from __future__ import annotations

import re
from typing import Any

from flowcore.batch.jobfile.schema import TASK_MODELS, sweepable


def with_sweep_placeholders(data: dict) -> tuple[dict, set[tuple[int, str]]]:
    """A shallow copy of the document in which a task field given only in `sweep:` holds the
    sweep's first value, so that required fields (e.g. target_skeleton) may be swept. Every swept
    value is validated later, per expanded task."""
    tasks = data.get("tasks")
    if not isinstance(tasks, list):
        return data, set()
    out_tasks, marks = [], set()
    for i, t in enumerate(tasks):
        sweep = t.get("sweep") if isinstance(t, dict) else None
        kind = t.get("kind") if isinstance(t, dict) else None
        model = TASK_MODELS.get(kind) if isinstance(kind, str) else None
        if isinstance(sweep, dict) and model is not None:
            t = dict(t)
            for k, values in sweep.items():
                if (sweepable(t.get("kind"), k) and k not in t
                        and isinstance(values, list) and values):
                    t[k] = values[0]
                    marks.add((i, k))
        out_tasks.append(t)
    return {**data, "tasks": out_tasks}, marks


def value_slug(v: Any) -> str:
    """A short, id-safe text for a swept value: 0.1 -> '0.1', True -> 'true', 'very sad' -> 'very-sad'."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v).replace("e+", "e").replace("inf", "x")
    text = str(v)
    if "/" in text or "\\" in text:  # a path: its last component without motion suffixes
        text = re.split(r"[/\\]", text.rstrip("/\\"))[-1]
        for suf in (".gz", ".bvh", ".npz"):
            if text.lower().endswith(suf):
                text = text[: -len(suf)]
    s = re.sub(r"[^a-z0-9.]+", "-", text.lower()).strip("-.")[:32].strip("-.")
    return s or "x"


# --------------------------------------------------------------------------------------------------
# Human-readable plan
# --------------------------------------------------------------------------------------------------


_MOTION_SUFFIXES = (".bvh.gz", ".bvh", ".npz", ".gz")


def value_name(v: Any) -> str:
    """How a swept value reads on a page: a path shows as its character (folder) or file name without
    motion suffixes ('${data_root}/mixamo/BigVegas' -> 'BigVegas'), numbers as written (0.1 -> '0.1')."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    text = str(v)
    if "/" in text or "\\" in text:
        text = re.split(r"[/\\]", text.rstrip("/\\"))[-1]
        for suf in _MOTION_SUFFIXES:
            if text.lower().endswith(suf):
                text = text[: -len(suf)]
                break
    return text


def value_label(key: str, v: Any) -> str:
    """The default label part for one swept value: text values (skeletons, characters, methods,
    prompts) by name ('BigVegas', 'copy'), numbers and booleans with their key ('tau_min 0.1')."""
    if isinstance(v, (bool, int, float)):
        return f"{key} {value_name(v)}"
    return value_name(v)


def member_label(own_label: str | None, group: str, swept: list[str], extra: list[str]) -> str:
    """A member's default label: the task's `label` (else its swept values, else its id) followed by
    what tells the members apart: 'BigVegas', 'tau_min 0.1', 'Walk (sample 1)', 'walk (sample 1)'."""
    if own_label is not None:
        detail = swept + extra
        return f"{own_label} ({', '.join(detail)})" if detail else own_label
    name = ", ".join(swept) if swept else group
    return f"{name} ({', '.join(extra)})" if extra else name


#: `group[selector]`: a member of an expanded task by its swept value(s), e.g. `to-char[BigVegas]`,
#: `kaya-sweep[tau_min 0.1]`, `edit[tau_min=0.1, sample=1]`.
SELECTOR_RE = re.compile(r"^([a-z0-9][a-z0-9_.-]*)\[(.+)\]$", re.S)


def _same(selector: str, key: str, v: Any) -> bool:
    s = selector.strip().lower()
    forms = {value_name(v).lower(), value_label(key, v).lower(), str(v).lower(), value_slug(v)}
    if s in forms:
        return True
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        try:
            return float(s) == float(v)
        except ValueError:
            return False
    return False


def matches(selector: str, coords: dict[str, Any]) -> bool:
    """Whether a member with swept values `coords` (key -> value, `sample` -> k) fits `selector`: the
    whole text names one of its values, else each comma-separated part does (`key=value` or a value)."""
    def one(part: str) -> bool:
        key, eq, value = part.partition("=")
        if eq and key.strip() in coords:
            return _same(value, key.strip(), coords[key.strip()])
        return any(_same(part, k, v) for k, v in coords.items())

    if one(selector) and "=" not in selector:
        return True
    return all(one(p) for p in selector.split(",") if p.strip()) and bool(selector.strip(", "))
