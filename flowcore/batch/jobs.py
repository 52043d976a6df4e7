"""Job files: read, validate, expand and resolve `jobs/*.yaml` into a plan (a Job of PlannedTasks in run
order, comparisons and studies). Only reads and checks: it never runs a model or renders.

The parts live in flowcore.batch.jobfile: the YAML loader with line marks (marks), the schema
(schema), the resolution of sweeps and references (resolve, sweeps, paths) and the plan (plan). Every
problem is a JobError naming the file, line and column and what was expected.

The names below are re-exported because the runner, pages, studies, CLI and tests import them from
here (one import path for users of a job's plan).
"""

from __future__ import annotations

from pathlib import Path

from flowcore.base.errors import JobError
from flowcore.batch.jobfile.marks import MAX_JOB_BYTES, MAX_YAML_DEPTH, MAX_YAML_NODES, Mark, read_limited
from flowcore.batch.jobfile.plan import (
    Job,
    MotionRef,
    PlannedComparison,
    PlannedCriterion,
    PlannedItem,
    PlannedStudy,
    PlannedTask,
    SkeletonRef,
    plan_text,
    resolve_data_root,
    safe_output_path,
)
from flowcore.batch.jobfile.resolve import Resolver
from flowcore.batch.jobfile.schema import (
    MAX_EXPANDED_TASKS,
    OKABE_ITO,
    Comparison,
    Defaults,
    ImportTask,
    JobFile,
    RenderSpec,
    Study,
    merge_render,
    method_colors,
)

__all__ = [
    "MAX_EXPANDED_TASKS", "MAX_JOB_BYTES", "MAX_YAML_DEPTH", "MAX_YAML_NODES", "OKABE_ITO", "Comparison",
    "Defaults", "ImportTask", "Job", "JobFile", "Mark", "MotionRef", "PlannedComparison", "PlannedCriterion",
    "PlannedItem", "PlannedStudy", "PlannedTask", "RenderSpec", "SkeletonRef", "Study", "load_job",
    "merge_render", "method_colors", "parse_job", "plan_text", "resolve_data_root", "safe_output_path",
]


def load_job(path: str | Path, data_root: str | Path | None = None) -> Job:
    """Read, validate, expand and resolve a job file. Raises JobError with file:line:col."""
    path = Path(path)
    raw = read_limited(path, MAX_JOB_BYTES, "job file", JobError)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise JobError(f"job file is not UTF-8 text (byte {exc.start})", path) from None
    return parse_job(text, path, data_root)


def parse_job(text: str, file: str | Path, data_root: str | Path | None = None) -> Job:
    """Like load_job for text already read; `file` names it in errors and anchors relative paths."""
    return Resolver(text, Path(file), resolve_data_root(data_root)).run()
