"""Run a job: the orchestration of model tasks, rendering, pages, user studies and the manifest.

How it runs:
- Model tasks run in this process, dependencies first (the job plan is already in run order),
  through an `Executor` (flowcore.batch.execution; by default flowcore.model.api with one Engine per
  checkpoint); tasks that can share one sampler run are batched (`batch_tasks`).
- Rendering (flowcore.batch.rendering) runs in a pool of worker processes (`jobs` > 1) while later
  model tasks continue, or inline with jobs == 1.
- Cache (flowcore.batch.planning): a task is skipped when `tasks/<id>/task.json` holds the same
  motion key and every file it lists still has the recorded sha256 (flowcore.batch.manifest), so a
  file from an interrupted run (all writes are temp + rename, task.json last) is never trusted.
- A lock (flowcore.batch.layout) stops two runs writing one output folder; `shard=(i, n)` runs a
  deterministic share of the tasks, `merge=True` then builds pages and studies from all shards'
  outputs.
- Pages (flowcore.batch.pages), studies (flowcore.batch.study) and run.json (flowcore.batch.manifest)
  come last.
- Stages (for cluster executors, flowcore.batch.executors): `stage="model:K"` makes only the motions of
  the tasks at dependency depth K (those below must be cached) and renders nothing; `stage="render"`
  makes no motion and renders; parts joined by "+" (`model:0+model:1+render`, what a member runs
  when the stages ask for the same resources) do each in turn, in one process. A slice that renders
  also renders the comparison rows whose cells are all in it. `should_stop` is asked before each
  task: a member told to stop by SIGTERM / SIGUSR1 (flowcore.batch.executors.member) finishes the
  task it is on and returns.
- `run_job` runs a job through the executor chosen on the command line or in the job file.

Output layout under `<out root>/<job output>/`: flowcore.batch.layout.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import sys
import time
import traceback
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import flowcore
from flowcore.base.atomic import atomic_write_text
from flowcore.base.errors import FlowreelError
from flowcore.batch import execution
from flowcore.batch.execution import Executor, TaskRequest, api_executor
from flowcore.batch.jobs import Job, PlannedTask
from flowcore.batch.layout import DISK_ERRNOS, Layout, check_writable, output_error, run_lock
from flowcore.batch.manifest import (Floors, RunResult, TaskRecord, has_files, load_unselected, motion_metrics,
                                     read_task_json, write_json_atomic, write_manifest, write_task_json)
from flowcore.batch.pages import Pages
from flowcore.batch.planning import (check_ids, code_versions, expand_ids, motion_files, motion_key, render_files,
                                     render_key, render_request, select_tasks, sha256_file)
from flowcore.batch.rendering import RenderPool, render_task


def error_line(layout: Layout, tid: str) -> str | None:
    """The first line of a task's error.txt (what went wrong, written by Runner._fail), if any."""
    try:
        with open(layout.error_txt(tid), encoding="utf-8", errors="replace") as fh:
            return fh.readline(2000).strip() or None
    except OSError:
        return None


def task_depths(job: Job) -> dict[str, int]:
    """Task id -> dependency depth: 0 for a task without sources in the job, else one more than its
    deepest source. Tasks of one depth form one model stage of a cluster run."""
    depth: dict[str, int] = {}
    for tid, t in job.tasks.items():  # run order: sources first
        depth[tid] = 1 + max((depth[d] for d in t.deps), default=-1)
    return depth


def parse_stage(stage: str | None) -> tuple[frozenset[int] | None, bool]:
    """(the dependency depths whose motions this run makes, None for all; whether it renders):
    'model:K' -> ({K}, False); 'render' -> ({}, True); 'model:0+model:1+render' -> ({0, 1}, True);
    None -> (None, True)."""
    if stage is None:
        return None, True
    depths: set[int] = set()
    render = False
    for part in stage.split("+"):
        kind, _, k = part.partition(":")
        if part == "render":
            render = True
        elif kind == "model" and k.isdigit():
            depths.add(int(k))
        else:
            raise FlowreelError(f"--stage expects model:K or render, or such parts joined by '+', got {stage!r}")
    return frozenset(depths), render


def run_job(job: Job, out_root: str | Path, options: Any) -> Any:
    """Run `job` through its executor (flowcore.batch.executors): `options.executor` (the command
    line) or the job file's `executor.kind`, the local pool by default. A slice (`--shard`), a stage
    or a merge is what a cluster member runs: here, locally, whatever the job file's kind. Returns an
    Outcome."""
    from flowcore.batch.executors import get_executor

    member = options.shard is not None or options.merge or options.stage is not None
    kind = options.executor or ("local" if member or job.executor is None else job.executor.kind)
    return get_executor(kind).run(job, Path(out_root), options)


def default_executor() -> Executor:
    """The model tasks of flowcore.model.api (`api_executor`) and the renderer (`render_task`)."""
    return api_executor(render=render_task)


class Runner:
    """One run of one job. See the module docstring."""

    def __init__(self, job: Job, out_root: str | Path, executor: Executor | None = None, jobs: int = 1,
                 force: Sequence[str] | None = None, shard: tuple[int, int] | None = None, merge: bool = False,
                 only: Sequence[str] | None = None, progress: bool | None = None, pages: bool = True,
                 batch_tasks: int | None = None, stage: str | None = None,
                 should_stop: Callable[[], bool] | None = None):
        from flowcore.base.defaults import BATCH_TASKS

        self.job = job
        self.batch_tasks = max(1, int(BATCH_TASKS if batch_tasks is None else batch_tasks))
        self.layout = Layout(job.output_dir(out_root))
        self.executor = executor
        self.jobs = max(1, int(jobs))
        self.shard = shard
        self.merge = merge
        self.pages = pages
        self.progress = progress
        self.codes = code_versions()
        self._ckpt: dict[str, str] = {}
        self._motions: dict[str, Any] = {}
        self._batched: dict[str, tuple[Any, float]] = {}  # task id -> (Motion made in a batch, seconds), until its turn
        self._batch_share: dict[str, float] = {}
        self._unbatchable: set[str] = set()  # cached tasks and those of a batch that failed: they run alone
        self._pool = RenderPool(self.jobs)  # render workers (jobs > 1), started on first use
        self.records: dict[str, TaskRecord] = {t: TaskRecord(t) for t in job.tasks}
        self._floor = Floors(self.layout, self.records)  # floor checks (flowcore.motion.grounding), per task
        check_ids(job, force or [], "--force")
        check_ids(job, only or [], "--only")
        self.force_all = force is not None and len(force) == 0
        self.force = set(expand_ids(job, force or []))
        self.selected = select_tasks(job, only, shard, merge)
        self.depth = task_depths(job)
        self.model_depths, self.render_on = parse_stage(stage)
        if self.model_depths and not self.render_on:  # a model stage: nothing deeper than its depths
            self.selected = [t for t in self.selected if self.depth[t] <= max(self.model_depths)]
        self.should_stop = should_stop
        self.stopped = False  # set when should_stop() answered True: the rest of the slice is left undone

    # ---- keys
    def checkpoint(self, model: str) -> str:
        if model not in self._ckpt:
            if self.executor is None:
                raise FlowreelError("no model executor available for model tasks")
            self._ckpt[model] = self.executor.checkpoint_id(model)
        return self._ckpt[model]

    def motion_key(self, t: PlannedTask) -> str:
        source = self.records[t.source.task].motion_key if t.source is not None and t.source.task else None
        ckpt = self.checkpoint(t.model) if t.uses_model else None  # baselines: no checkpoint in the key
        return motion_key(t, source, ckpt, self.codes)

    def render_key(self, t: PlannedTask, mkey: str, spec: Mapping[str, Any] | None = None) -> str:
        """Every input of a render (flowcore.batch.planning.render_key); `spec`: the task's own by default."""
        return render_key(t, mkey, t.render if spec is None else spec, self.codes)

    # ---- cache
    def _write_task_json(self, t: PlannedTask, rec: TaskRecord) -> None:
        if rec.status in ("done", "cached"):  # an error.txt of an earlier failed run is stale now
            with contextlib.suppress(FileNotFoundError):
                self.layout.error_txt(t.id).unlink()
        try:
            write_task_json(self.layout, t, rec, self.codes, self._ckpt.get(t.model) if t.model else None)
        except OSError as exc:  # disk full while recording: the task failed, the run goes on
            if exc.errno not in DISK_ERRNOS:
                raise
            self._fail(t, rec, exc, phase="write")

    def _cache_hit(self, t: PlannedTask, motion_key: str) -> dict | None:
        """The task's stored manifest when its motion is cached under `motion_key` and its files
        are intact (and the task is not forced), else None."""
        old = read_task_json(self.layout, t.id)
        if (not (self.force_all or t.id in self.force) and old and old.get("motion_key") == motion_key
                and has_files(self.layout, t.id, old, motion_files(t))):
            return old
        return None

    # ---- model phase
    def _load_motion(self, tid: str):
        from flowcore.motion.motion import Motion

        if tid not in self._motions:
            if len(self._motions) > 16:
                self._motions.pop(next(iter(self._motions)))
            self._motions[tid] = Motion.load(self.layout.motion_npz(tid))
        return self._motions[tid]

    def _make_motion(self, t: PlannedTask, bar) -> Any:
        if t.id in self._batched:  # made in a batch with an earlier task (_prefetch)
            m, self._batch_share[t.id] = self._batched.pop(t.id)
            return m
        if t.kind == "import":
            return execution.crop_source(t, execution.import_motion(t), self.job.file)
        source = self._load_motion(t.source.task) if (t.source and t.source.task) else None
        if t.source and t.source.file:
            source = execution.source_file_motion(t)
        if source is not None:
            source = execution.crop_source(t, source, self.job.file)
        if not t.uses_model:
            return execution.baseline_motion(t, source)
        if self.executor is None or t.kind not in self.executor.model:
            raise FlowreelError(f"no model function for task kind '{t.kind}' (flowcore.batch.execution)")

        def progress(step: int, total: int) -> None:
            if bar is not None:
                bar.set_postfix_str(f"{t.id} step {step}/{total}")

        return self.executor.model[t.kind](TaskRequest(task=t, source=source, model=t.model or "default",
                                                       progress=progress))

    def _run_model(self, t: PlannedTask, rec: TaskRecord, bar) -> None:
        from flowcore.motion.motion import save_motion

        t0 = time.perf_counter()
        m = self._make_motion(t, bar)
        if m.contacts is None:
            m = m.with_contacts()
        m.meta.update({"task": t.id, "kind": t.kind, "params": t.params, "motion_key": rec.motion_key,
                       "flowreel": flowcore.__version__})
        if "method" in t.params:  # retarget: flow / copy / copy_ik
            m.meta["method"] = t.params["method"]
        save_motion(m, self.layout.motion_npz(t.id))
        save_motion(m, self.layout.motion_bvh(t.id))
        pos = m.positions()
        foot = m.skeleton.contact_joints() if m.skeleton.has_contact_joints() else None
        metrics = motion_metrics(pos, m.contacts, m.fps, foot)
        fit = m.meta.get("fit_error_mm")  # a position-only source's IK fit (flowcore.motion.ikfit), issue 22
        if isinstance(fit, dict):
            metrics.update({f"fit error {k.removesuffix('_mm')} (mm)": float(v) for k, v in fit.items()
                            if k in ("mean_mm", "max_mm")})
        write_json_atomic(self.layout.metrics(t.id), metrics)
        # Dependants read the saved file (float32), exactly as a later run or another cluster member
        # does, so a task's output never depends on where or when its source was made.
        self._motions.pop(t.id, None)
        rec.model_s = time.perf_counter() - t0 + self._batch_share.pop(t.id, 0.0)
        rec.frames, rec.fps = m.n_frames, m.fps
        rec.prompt_check = m.meta.get("prompt_check")  # issue 25: the prompt outside the vocabulary, on pages
        rec.fit_error_mm = fit if isinstance(fit, dict) else None
        rec.files = {n: sha256_file(self.layout.task_dir(t.id) / n) for n in motion_files(t)}

    def _prefetch(self, t: PlannedTask, bar) -> None:
        """Run `t` together with the later selected tasks that can share its forward pass
        (Executor.batch_key: same checkpoint, length and sampler settings; at most
        `batch_tasks`, default flowcore.base.defaults.BATCH_TASKS), keeping their motions for their own
        turn in the task loop. A batch that fails leaves nothing behind: its tasks then run one by
        one and report their own errors."""
        ex = self.executor
        if (self.batch_tasks < 2 or ex is None or ex.batch_key is None or t.id in self._batched
                or t.id in self._unbatchable or not t.uses_model):
            return
        key = ex.batch_key(t)
        if key is None or t.kind not in ex.batch:
            return
        group: list[PlannedTask] = []
        for tid in self.selected[self.selected.index(t.id):]:
            u = self.job.tasks[tid]
            if len(group) >= self.batch_tasks:
                break
            if (tid in self._batched or tid in self._unbatchable or not u.uses_model or ex.batch_key(u) != key
                    or any(self.records[d].status not in ("done", "cached") for d in u.deps)):
                continue
            if self._cache_hit(u, self.motion_key(u)) is None:
                group.append(u)
            else:  # cached: its own turn finds it so; never check its files again here
                self._unbatchable.add(tid)
        if len(group) < 2:
            return

        def progress(step: int, total: int) -> None:
            if bar is not None:
                bar.set_postfix_str(f"{len(group)} tasks from {t.id}: step {step}/{total}")

        reqs = [TaskRequest(task=u, source=None, model=u.model or "default", progress=progress) for u in group]
        t0 = time.perf_counter()
        try:
            motions = ex.batch[t.kind](reqs)
        except Exception:  # noqa: BLE001 - each task reruns alone and records its own error
            self._unbatchable.update(u.id for u in group)
            return
        share = (time.perf_counter() - t0) / len(group)  # each task's model_s: its share of the batch
        self._batched.update({u.id: (m, share) for u, m in zip(group, motions)})

    def _cache_only(self, t: PlannedTask) -> bool:
        """Whether this run may only find `t`'s motion in the cache (an earlier stage makes it)."""
        return self.model_depths is not None and self.depth[t.id] not in self.model_depths

    def _not_made(self, t: PlannedTask, rec: TaskRecord) -> None:
        """A cache-only task whose motion is not there: failed (its error.txt) or missing."""
        first = error_line(self.layout, t.id)
        rec.status, rec.error = ("failed", first) if first else ("missing", "its motion was not made")

    def _model_step(self, t: PlannedTask, rec: TaskRecord, bar) -> None:
        rec.motion_key = self.motion_key(t)
        old = self._cache_hit(t, rec.motion_key)
        if old is None and self._cache_only(t):
            self._not_made(t, rec)
            return
        if old is not None:
            names = motion_files(t)
            rec.status = "cached"
            rec.files = {n: old["files"][n] for n in names}
            rec.frames, rec.fps, rec.model_s = old.get("frames"), old.get("fps"), old.get("model_s")
            rec.prompt_check, rec.fit_error_mm = old.get("prompt_check"), old.get("fit_error_mm")
            rec.render_key = self.render_key(t, rec.motion_key)
            rnames = render_files(t)
            if old.get("render_key") == rec.render_key and has_files(self.layout, t.id, old, rnames):
                rec.files.update({n: old["files"][n] for n in rnames})
                rec.render_s = old.get("render_s")
                rec.video_frames, rec.video_fps = old.get("video_frames"), old.get("video_fps")
                rec.backend = old.get("backend")
            else:
                rec.render_key = None  # needs rendering
            return
        # Redo: drop the old manifest first so nothing from a half-finished redo is trusted.
        with contextlib.suppress(FileNotFoundError):
            self.layout.task_json(t.id).unlink()
        self._run_model(t, rec, bar)
        rec.status = "done"
        rec.render_key = None
        self._write_task_json(t, rec)  # the motion is trusted from now on, even if rendering is cut short

    # ---- render phase
    def _render_needed(self, t: PlannedTask, rec: TaskRecord) -> bool:
        return self.render_on and bool(render_files(t)) and rec.render_key is None  # a key: the cached render is still valid

    def _finish_render(self, t: PlannedTask, rec: TaskRecord, result: dict) -> None:
        rec.render_s = float(result.get("seconds", 0.0))
        rec.video_frames, rec.video_fps = result.get("frames"), result.get("fps")
        rec.backend = result.get("backend")  # which renderer drew it (gl / raster), issue 26
        for n in render_files(t):
            rec.files[n] = sha256_file(self.layout.task_dir(t.id) / n)
        rec.render_key = self.render_key(t, rec.motion_key)
        if rec.status == "cached":
            rec.status = "done"

    def _render_inline(self, t: PlannedTask, rec: TaskRecord, req: dict, bar) -> None:
        try:
            self._finish_render(t, rec, self.executor.render(req))
        except KeyboardInterrupt:
            raise
        except Exception as exc:  # noqa: BLE001
            self._fail(t, rec, exc, phase="render")
        self._write_task_json(t, rec)
        bar.update(1)

    def _collect(self, pending: dict, bar, block: bool) -> None:
        if not pending:
            return
        done, _ = cf.wait(list(pending), timeout=None if block else 0,
                          return_when=cf.ALL_COMPLETED if block else cf.FIRST_COMPLETED)
        for fut in done:
            t, rec = pending.pop(fut)
            try:
                self._finish_render(t, rec, fut.result())
            except Exception as exc:  # noqa: BLE001
                self._fail(t, rec, exc, phase="render")
            self._write_task_json(t, rec)
            bar.update(1)

    # ---- main
    def run(self) -> RunResult:
        from tqdm import tqdm

        lay = self.layout
        check_writable(lay.root)
        started = datetime.now(timezone.utc)
        t_start = time.perf_counter()
        with run_lock(lay, self.shard):
            self._remove_stale_temps()
            bar = tqdm(total=len(self.selected) * 2, desc=f"{self.job.name}", unit="step",
                       disable=(not self.progress) if self.progress is not None else None, file=sys.stderr)
            pending: dict[cf.Future, tuple[PlannedTask, TaskRecord]] = {}
            try:
                for tid in self.selected:
                    if self.should_stop is not None and self.should_stop():
                        self.stopped = True  # told to stop (preemption): the task before is complete
                        break
                    t = self.job.tasks[tid]
                    rec = self.records[tid]
                    blocked = [d for d in t.deps if self.records[d].status not in ("done", "cached")]
                    if blocked:
                        rec.status, rec.error = "blocked", f"needs {', '.join(blocked)}"
                        bar.update(2)
                        continue
                    try:
                        if not self._cache_only(t):
                            self._prefetch(t, bar)
                        self._model_step(t, rec, bar)
                    except KeyboardInterrupt:
                        raise
                    except Exception as exc:  # noqa: BLE001 - recorded per task, the run goes on
                        self._fail(t, rec, exc)
                        bar.update(2)
                        continue
                    bar.update(1)
                    if rec.status not in ("done", "cached") or (self._cache_only(t) and not self.render_on):
                        bar.update(1)  # not made by its stage, or made by an earlier one: nothing to record
                        continue
                    if not self._render_needed(t, rec):
                        self._write_task_json(t, rec)
                        bar.update(1)
                        continue
                    if self.executor is None or self.executor.render is None:
                        self._fail(t, rec, FlowreelError("no renderer available"))
                        bar.update(1)
                        continue
                    req = render_request(t, lay)
                    if self.jobs > 1:
                        pending[self._pool.submit(self.executor.render, req)] = (t, rec)
                        self._collect(pending, bar, block=False)
                    else:
                        self._render_inline(t, rec, req, bar)
                self._collect(pending, bar, block=True)
                if self.shard is not None and self.render_on and not self.stopped and self.job.comparisons:
                    self._pages().render_slice_rows(set(self.selected))  # the merge then finds them
            except BaseException:
                self._pool.close(cancel=True)
                raise
            finally:
                bar.close()
            load_unselected(self.job, lay, self.records)
            self._recorded_failures()
            index = None
            try:
                if self.shard is None and self.pages:
                    # comparison-row renders go to the render workers first; the study clips and the
                    # row plots are made meanwhile, then the pages wait for the renders
                    pages = self._pages()
                    renders = pages.prerender_rows()
                    self.build_studies()
                    if renders:  # the plots, meanwhile, in this process
                        pages.prerender_plots()
                    for f in renders:
                        with contextlib.suppress(Exception):
                            f.result()
                    index = pages.build()
                manifest = write_manifest(self.job, lay, self.records, self.codes, self._ckpt, self._floor, started,
                                          time.perf_counter() - t_start, self.shard, self.merge)
                if index is not None:  # supplementary videos (flowcore.batch.videos): after the pages and run.json
                    from flowcore.batch.videos import build_job_videos
                    build_job_videos(self.job, lay, self.records, self.codes, pages=pages)
            except OSError as exc:  # disk full, folder made read-only meanwhile: one line, naming the file
                raise output_error(exc, lay.root, "writing pages, studies and run.json") from None
            finally:
                self._pool.close(cancel=sys.exc_info()[0] is not None)
        return RunResult(out_dir=lay.root, index=index, records=self.records, manifest=manifest)

    def _remove_stale_temps(self) -> None:
        """Temporaries of a killed earlier run (see flowcore.base.atomic). Under the exclusive lock the
        whole output folder is ours; a shard only owns its own tasks' folders."""
        from flowcore.base.atomic import remove_stale_temps

        lay = self.layout
        if self.shard is None:
            remove_stale_temps(lay.root)
            # Work folders of a study build killed mid-way (flowcore.batch.study builds in
            # study/<id>/.participant.<random>/ and renames it into place when done).
            import shutil

            for work in lay.root.joinpath("study").glob("*/.participant.*"):
                if work.is_dir() and not work.is_symlink():
                    shutil.rmtree(work, ignore_errors=True)
        else:
            for tid in self.selected:
                remove_stale_temps(lay.task_dir(tid))

    def _recorded_failures(self) -> None:
        """Tasks this run did not make that failed in another run (a shard, a cluster member): their
        error.txt, and for a merge the members that died without one (flowcore.batch.executors)."""
        for tid, rec in self.records.items():
            if rec.status == "missing":
                first = error_line(self.layout, tid)
                if first:
                    rec.status, rec.error = "failed", first
        if self.merge:
            from flowcore.batch.executors.state import member_failures

            for tid, why in member_failures(self.job, self.layout).items():
                if self.records[tid].status == "missing":
                    self.records[tid].status, self.records[tid].error = "failed", why

    def survey(self) -> dict[str, TaskRecord]:
        """Every selected task's state from the cache without computing anything: cached (motion and
        renders valid), failed (error.txt), blocked (a source is not made) or missing."""
        for tid in self.selected:
            t, rec = self.job.tasks[tid], self.records[tid]
            if any(self.records[d].status != "cached" for d in t.deps):
                rec.status, rec.error = "blocked", "needs " + ", ".join(
                    d for d in t.deps if self.records[d].status != "cached")
                first = error_line(self.layout, tid)
                if first:
                    rec.status, rec.error = "failed", first
                continue
            rec.motion_key = self.motion_key(t)
            old = self._cache_hit(t, rec.motion_key)
            rnames = render_files(t)
            if old is not None and (not rnames or (old.get("render_key") == self.render_key(t, rec.motion_key)
                                                   and has_files(self.layout, tid, old, rnames))):
                rec.status, rec.error = "cached", None
            elif old is not None:
                rec.status, rec.error = "missing", "not rendered yet"
            else:
                self._not_made(t, rec)
        return self.records

    def _fail(self, t: PlannedTask, rec: TaskRecord, exc: BaseException, phase: str = "model") -> None:
        rec.status = "failed"
        if isinstance(exc, OSError) and exc.errno in DISK_ERRNOS:
            exc = output_error(exc, self.layout.task_dir(t.id), f"writing the outputs of task {t.id}")
        msg = str(exc) if isinstance(exc, FlowreelError) else f"{type(exc).__name__}: {exc}"
        rec.error = f"{phase}: {msg}"
        try:
            atomic_write_text(self.layout.error_txt(t.id), rec.error + "\n\n" + "".join(traceback.format_exception(exc)))
        except OSError:
            pass
        with contextlib.suppress(FileNotFoundError):
            self.layout.task_json(t.id).unlink()
        print(f"flowreel run: task {t.id} failed ({rec.error})", file=sys.stderr)

    # ---- pages and studies
    def _pages(self) -> Pages:
        return Pages(self.job, self.layout, self.records, self.codes, self._floor, self.render_key,
                     render=self.executor.render if self.executor is not None else None, pool=self._pool,
                     jobs=self.jobs)

    def build_pages(self) -> Path:
        """Index page and one page per comparison (flowcore.batch.pages)."""
        return self._pages().build()

    def build_studies(self) -> None:
        """Build each study's package unless its inputs are unchanged since the last build."""
        from flowcore.batch import study as S

        S.build_job_studies(self.job, self.layout, {tid: r.files for tid, r in self.records.items()},
                            self.codes["render_code"], progress=bool(self.progress))
