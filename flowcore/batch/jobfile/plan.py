"""The resolved plan of a job: tasks after defaults, sweeps, samples and references (PlannedTask, in
run order), comparison pages and studies, and the Job that holds them; what `flowreel validate`
prints (plan_text). Made by flowcore.batch.jobfile.resolve, read by the runner, pages and studies.

Outputs live in `<output root>/<job output>/`; ids are slugs and `safe_output_path` refuses anything
that would land outside (`..`, absolute paths, symlinks pointing out).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from flowcore.base.errors import InputError
from flowcore.batch.jobfile.marks import Mark
from flowcore.batch.jobfile.schema import Defaults


@dataclass(frozen=True)
class SkeletonRef:
    """A skeleton named in a job: `default`, a preset, a T-pose BVH file or a character folder."""

    kind: Literal["default", "preset", "bvh", "character"]
    name: str
    path: str | None = None  # absolute, for bvh/character
    tpose: str | None = None  # character folders: the T-pose file found for it, if any

    def to_dict(self) -> dict:
        return {"kind": self.kind, "name": self.name, "path": self.path, "tpose": self.tpose}


@dataclass(frozen=True)
class MotionRef:
    """Where a task's input motion comes from: another task's output or a file (absolute path)."""

    task: str | None = None
    file: str | None = None

    def to_dict(self) -> dict:
        return {"task": self.task} if self.task else {"file": self.file}


@dataclass
class PlannedTask:
    """One task after defaults, sweeps, samples and references are resolved.

    `params` holds every model parameter with its final value (prompt, seed, steps, solver, weights,
    frames/seconds, tau_min, ...); `spec()` is what defines the outputs (used for cache keys).
    """

    id: str
    kind: str
    group: str  # the id written in the job file
    label: str
    method: str
    params: dict[str, Any]
    render: dict[str, Any]
    source: MotionRef | None = None
    skeleton: SkeletonRef | None = None  # generate: its skeleton; retarget kinds: the target
    model: str | None = None  # "default" or an absolute checkpoint path; None for import
    deps: tuple[str, ...] = ()
    index: int = 0  # position in the job file's task list
    where: Mark | None = None

    @property
    def uses_model(self) -> bool:
        """Whether running this task needs a checkpoint (false for imports and the copy baselines),
        so a job of such tasks never loads the model and its keys hold no checkpoint id."""
        return self.kind != "import" and self.params.get("method", "flow") == "flow"

    def spec(self) -> dict:
        return {
            "kind": self.kind,
            "params": self.params,
            "render": self.render,
            "source": self.source.to_dict() if self.source else None,
            "skeleton": self.skeleton.to_dict() if self.skeleton else None,
            "model": self.model,
        }

    def to_dict(self) -> dict:
        d = {"id": self.id, "group": self.group, "label": self.label, "method": self.method}
        d.update(self.spec())
        d["deps"] = list(self.deps)
        d["line"] = self.where.line if self.where else None
        return d


@dataclass
class PlannedComparison:
    id: str
    title: str
    description: str | None
    columns: list[str]
    rows: list[tuple[str, list[str | None]]]  # (row label, task ids; None = empty cell)
    plots: list[str]
    metrics: bool
    camera: str = "shared"  # shared | per-clip
    render: dict[str, Any] = field(default_factory=dict)  # the comparison's render keys given in the job

    def to_dict(self) -> dict:
        return {"id": self.id, "title": self.title, "description": self.description,
                "columns": self.columns, "rows": [{"label": l, "cells": c} for l, c in self.rows],
                "plots": self.plots, "metrics": self.metrics, "camera": self.camera, "render": self.render}


@dataclass
class PlannedCriterion:
    id: str
    label: str
    question: str


@dataclass
class PlannedItem:
    a: str  # task ids
    b: str
    method_a: str
    method_b: str
    source: str | None
    prompt: str | None
    source_prompt: str | None


@dataclass
class PlannedStudy:
    id: str
    title: str
    instructions: str | None
    criteria: list[PlannedCriterion]
    items: list[PlannedItem]
    sets: int
    items_per_set: int | None
    seed: int
    attention_repeat: bool
    attention_obvious: bool
    attention_criteria: list[str]
    render: dict[str, Any] = field(default_factory=dict)  # study.render keys given in the job

    def to_dict(self) -> dict:
        return {
            "id": self.id, "title": self.title, "instructions": self.instructions,
            "criteria": [vars(c) for c in self.criteria], "items": [vars(i) for i in self.items],
            "sets": self.sets, "items_per_set": self.items_per_set, "seed": self.seed,
            "attention": {"repeat": self.attention_repeat, "obvious": self.attention_obvious,
                          "criteria": self.attention_criteria},
            "render": self.render,
        }


@dataclass
class Job:
    """A validated job: tasks in run order (dependencies first), comparisons and studies."""

    name: str
    title: str
    description: str | None
    file: Path
    output: str  # relative folder under the output root
    data_root: Path
    defaults: Defaults
    tasks: dict[str, PlannedTask]
    groups: dict[str, list[str]]  # id written in the file -> expanded task ids
    comparisons: list[PlannedComparison] = field(default_factory=list)
    studies: list[PlannedStudy] = field(default_factory=list)
    executor: Any = None  # the `executor:` block (flowcore.batch.jobfile.executor_schema.ExecutorBlock)

    def output_dir(self, root: str | Path) -> Path:
        """The job's output folder under `root` (checked: inside root, no symlink escape)."""
        return safe_output_path(root, *self.output.split("/"))

    def to_dict(self) -> dict:
        return {
            "name": self.name, "title": self.title, "description": self.description,
            "file": str(self.file), "output": self.output, "data_root": str(self.data_root),
            "tasks": [t.to_dict() for t in self.tasks.values()],
            "groups": self.groups,
            "comparisons": [c.to_dict() for c in self.comparisons],
            "studies": [s.to_dict() for s in self.studies],
        }


# --------------------------------------------------------------------------------------------------
# Paths
# --------------------------------------------------------------------------------------------------

def resolve_data_root(value: str | Path | None = None) -> Path:
    """The data root for `${data_root}`: the argument, else $FLOWREEL_DATA_ROOT, else ../shared/data
    next to the repository (the layout this project is developed in)."""
    if value is None:
        value = os.environ.get("FLOWREEL_DATA_ROOT")
    if value is None:
        value = Path(__file__).resolve().parents[3].parent / "shared" / "data"
    return Path(value).expanduser().resolve()


def safe_output_path(root: str | Path, *parts: str) -> Path:
    """`root/parts...`, refusing '..', absolute parts, and existing symlinks that lead outside root.

    Raises InputError naming the offending path. `root` itself may be a symlink (the user chose it).
    """
    root_real = Path(root).resolve()
    for p in parts:
        if not p or p in (".", "..") or "/" in p or "\\" in p or "\x00" in p or Path(p).is_absolute():
            raise InputError(f"output path component {p!r} is not allowed: expected a plain name "
                             "(no '..', no '/', not absolute)", root)
    target = root_real.joinpath(*parts)
    real = target.resolve()
    if real != root_real and not real.is_relative_to(root_real):
        raise InputError(f"refusing to write outside the output folder {root_real}: {target} leads to "
                         f"{real} (a symlink?)", target)
    return target


# --------------------------------------------------------------------------------------------------
# Human-readable plan
# --------------------------------------------------------------------------------------------------

def plan_text(job: Job, output_root: str | Path | None = None) -> str:
    """The resolved plan as text (what `flowreel validate` prints)."""
    from flowcore.base.defaults import OUT_ROOT

    out_dir = Path(output_root or OUT_ROOT) / job.output
    lines = [f"job {job.name!r} ({job.file}) -> {out_dir}/",
             f"  data root: {job.data_root}",
             f"  {len(job.tasks)} task(s) in run order:"]
    width = min(max((len(t) for t in job.tasks), default=4), 48)
    for t in job.tasks.values():
        p = dict(t.params)
        bits = []
        if t.source:
            bits.append(f"source={t.source.task or t.source.file}")
        if t.skeleton:
            bits.append(f"skeleton={t.skeleton.name}" if t.kind == "generate" else f"target={t.skeleton.name}")
        for k, v in p.items():
            if v is None:
                continue
            bits.append(f"{k}={json.dumps(v) if isinstance(v, str) else v}")
        if t.model and t.model != "default":
            bits.append(f"model={t.model}")
        lines.append(f"    {t.id:<{width}}  {t.kind:<13} " + " ".join(bits))
    for c in job.comparisons:
        lines.append(f"  comparison {c.id!r}: {len(c.rows)} row(s) x {len(c.columns)} column(s) "
                     f"[{', '.join(c.columns)}] plots: {', '.join(c.plots) or 'none'}")
    for s in job.studies:
        lines.append(f"  study {s.id!r}: {len(s.items)} item(s), {s.sets} set(s), criteria "
                     f"{', '.join(c.id for c in s.criteria)}, attention checks: "
                     f"{'repeat ' if s.attention_repeat else ''}{'obvious' if s.attention_obvious else ''}".rstrip())
    return "\n".join(lines)
