"""Model execution: how a planned task (flowcore.batch.jobs.PlannedTask) becomes a motion.

Model tasks run in the runner's process, dependencies first; the callables come from an `Executor`
(by default `api_executor`: flowcore.model.api, one Engine per checkpoint, loaded on first use). A
task's parameters reach the API as one typed object (flowcore.base.defaults.TASK_PARAMS: the classes
the job schema resolves `params` with), so no parameter name is spelled here. `import` tasks
(flowcore.motion.loading.load_motion + crop) and the model-free retarget baselines run here too.

This module's import closure is part of the model-code version in every motion key
(flowcore.batch.planning.MODEL_CODE): it imports nothing of the job schema, the pages or the
renderer (tasks are only read through their attributes).
"""

from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from flowcore.base.defaults import GenerateParams, params_class
from flowcore.base.errors import FlowreelError, InputError


@dataclass
class TaskRequest:
    """What a model-task callable receives.

    task.params holds the resolved parameters (prompt, seed, steps, solver, w_*, tau_min, frames or
    seconds, ...; `params_class(task.kind).from_params(task.params)` types them); task.skeleton the
    skeleton (generate) or target skeleton (retarget kinds) as a SkeletonRef (default | preset | bvh |
    character). `source` is the input motion for edit and retarget kinds. `progress(step, total)` may
    be called for a per-task progress bar.
    """

    task: Any  # flowcore.batch.jobs.PlannedTask
    source: Any | None  # flowcore.motion.motion.Motion
    model: str  # "default" or an absolute checkpoint path
    progress: Callable[[int, int], None] | None = None


@dataclass
class Executor:
    """The model and render functions a run uses.

    model: task kind -> callable(TaskRequest) -> Motion.
    checkpoint_id: model ("default" or a path) -> a content id (e.g. sha256 of the weights), part of
        the cache key of every model task.
    render: a top-level (picklable) function(dict) -> dict run in worker processes; see
        flowcore.batch.rendering.render_task.
    """

    model: Mapping[str, Callable[[TaskRequest], Any]]
    checkpoint_id: Callable[[str], str]
    render: Callable[[dict], dict] | None = None
    #: task kind -> callable(list of TaskRequest) -> list of Motion, one forward pass for tasks that
    #: share `batch_key` (same checkpoint, length and sampler settings); kinds without one run alone
    batch: Mapping[str, Callable[[Sequence[TaskRequest]], list[Any]]] = field(default_factory=dict)
    batch_key: Callable[[Any], Any] | None = None


def _checkpoint(model: str) -> str | None:
    """A task's `model` as flowcore.model.api takes it (None: the shipped default model)."""
    return None if model == "default" else model


def api_executor(render: Callable[[dict], dict] | None = None) -> Executor:
    """Adapter from planned tasks to flowcore.model.api: one `Engine` (model + text encoder) per
    checkpoint, loaded on first use and reused by every task of the run; skeletons through
    `api.resolve_skeleton`; sources at their own fps (the api resamples for the model and back);
    parameters typed by flowcore.base.defaults.params_class and run by `api.run_task` / `api.run_generate_batch`.
    `render`: the render function (flowcore.batch.runner.default_executor passes
    flowcore.batch.rendering.render_task; this module does not import the renderer)."""
    from flowcore.model import api

    engines: dict[str, Any] = {}

    def engine(model: str):
        if model not in engines:
            engines[model] = api.Engine.load(_checkpoint(model))
        return engines[model]

    def skeleton(req: TaskRequest, eng):
        ref = req.task.skeleton
        if ref is None or ref.kind == "default":
            return eng.skeleton
        return api.resolve_skeleton(ref.name if ref.kind == "preset" else ref.path, eng.skeleton)

    def source(req: TaskRequest, eng):
        # Passed at its own fps: api.transport runs the model at its rate in between and hands back the
        # source's frame count and fps (resampling here made a 60-fps clip come back at 30 fps, issue 22).
        return req.source

    def run(req: TaskRequest):
        e = engine(req.model)
        p = params_class(req.task.kind).from_params(req.task.params)
        return api.run_task(e, p, source(req, e), skeleton(req, e), progress=req.progress)

    def generate_many(reqs: Sequence[TaskRequest]):
        e = engine(reqs[0].model)
        ps = [GenerateParams.from_params(r.task.params) for r in reqs]
        return api.run_generate_batch(e, ps, [skeleton(r, e) for r in reqs], progress=reqs[0].progress)

    def batch_key(t: Any):
        """Tasks with equal keys share one sampler run: all but prompt, skeleton and seed equal."""
        if t.kind != "generate":
            return None
        p = GenerateParams.from_params(t.params)
        return (t.kind, t.model or "default", dataclasses.replace(p, prompt="", seed=0))

    return Executor(model={kind: run for kind in ("generate", "edit", "retarget", "edit_retarget")},
                    checkpoint_id=lambda model: api.checkpoint_id(_checkpoint(model)), render=render,
                    batch={"generate": generate_many}, batch_key=batch_key)


# --------------------------------------------------------------------------------------------------
# Import tasks, source crops, baselines (no model)
# --------------------------------------------------------------------------------------------------

def import_motion(t: Any):
    """An `import` task's motion: its file read through flowcore.motion.formats (`format`, `fps`,
    `scale`, `body_model`, `mean`, `std`, `member` as the task gives them). BVH rigs go onto the
    flowreel22 topology (or the task's `topology`: a name, a map file or `full`), their up axis
    detected unless given; other formats keep the skeleton they come with (SMPL-22 joints are fitted
    onto flowreel22, KIT onto kit21)."""
    from flowcore.motion.motion import require_frames
    from flowcore.motion.loading import load_motion

    p = t.params
    f = str(t.source.file)
    topo = p.get("topology")
    kwargs: dict[str, Any] = _format_kwargs(p)
    bvh = f.lower().endswith((".bvh", ".bvh.gz")) and kwargs.get("format", "auto") in ("auto", "bvh")
    if topo is None:
        if bvh:
            kwargs["topology"] = "flowreel22"
    elif topo.endswith((".yaml", ".yml")):
        kwargs["topology_map"] = topo
    elif topo != "full":
        kwargs["topology"] = topo
    if not f.lower().endswith(".npz") or p.get("up") is not None:  # a flowreel .npz is Y-up by format
        kwargs["up"] = p.get("up", "auto")
    return require_frames(load_motion(f, **kwargs), f)


def _format_kwargs(params: dict) -> dict[str, Any]:
    """load_motion's format options from a task's params (only those given)."""
    out: dict[str, Any] = {}
    for k in ("format", "fps", "body_model", "mean", "std", "member"):
        if params.get(k) is not None:
            out[k] = params[k]
    if params.get("scale") is not None:
        out["scale"] = float(params["scale"])
    return out


def source_file_motion(t: Any):
    """A model task's source read from a file: any format (flowcore.motion.formats), on flowreel22."""
    from flowcore.motion.motion import require_frames
    from flowcore.motion.loading import load_motion

    return require_frames(load_motion(t.source.file, topology="flowreel22"), t.source.file)


def crop_source(t: Any, m: Any, job_file: str | Path | None) -> Any:
    """The task's `start` / `seconds` crop of its source (Motion.cropped); only here, with the
    source loaded, can a start past the clip's end be found: the error names the task."""
    start, seconds = t.params.get("start", 0.0) or 0.0, t.params.get("seconds")
    if not start and seconds is None:
        return m
    try:
        return m.cropped(start, seconds)
    except InputError as exc:
        from_file = bool(t.source and t.source.file)
        src = t.source.file if from_file else f"the output of task '{t.source.task}'"
        text = str(exc)
        if exc.path and text.startswith(exc.path + ": "):  # name the clip's file once
            text = text[len(exc.path) + 2:]
            src += "" if from_file else f" ({exc.path})"
        raise InputError(f"task '{t.id}': cannot crop its source {src}: {text}", job_file,
                         t.where.line if t.where else None) from None


def baseline_target(ref: Any, model: str) -> Any:
    """The target Skeleton of a baseline retarget without loading the model: presets scale the
    checkpoint's default skeleton (its sidecar JSON), files and character folders are read."""
    from flowcore.model import api
    from flowcore.motion.topology import default_skeleton

    if ref is not None and ref.kind in ("bvh", "character"):
        return api.resolve_skeleton(ref.path, default_skeleton())
    base = default_skeleton()
    with contextlib.suppress(FlowreelError, OSError, ValueError, KeyError):
        base = api.checkpoint_skeleton(_checkpoint(model))
    return base if ref is None or ref.kind == "default" else api.resolve_skeleton(ref.name, base)


def baseline_motion(t: Any, source: Any) -> Any:
    """A model-free retarget (flowcore.motion.baselines: copy, copy_ik). Preset targets scale the
    checkpoint's default skeleton, read from its JSON sidecar, as `flow` retargets do, so the two
    sit on the same target; the weights are never loaded."""
    from flowcore.motion.retarget_methods import baseline_retarget

    target = baseline_target(t.skeleton, t.model or "default")
    m = baseline_retarget(t.params["method"], source, target)
    m.meta["method"] = t.params["method"]
    return m
