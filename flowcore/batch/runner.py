"""Run a job: model tasks, rendering, pages, user studies, and the `run.json` manifest.

How it runs:
- Model tasks run in this process, dependencies first (the job plan is already in run order); the
  callables come from an `Executor` (by default `flowcore.model.api.TASKS`), which loads each checkpoint
  and text encoder once. `import` tasks are run here (flowcore.motion.motion.load_motion + crop).
- Rendering runs in a pool of worker processes (`jobs` > 1, spawn context: no forked torch/GL
  state) while later model tasks continue, or inline with jobs == 1.
- Cache: each task's motion is keyed by sha256(resolved spec, its input's key or file hash,
  skeleton file hashes, checkpoint id, model-code version); its renders by sha256(motion key,
  every render setting (style, resolved colour, camera, text, poster frame, ...), the label and
  caption drawn, render-code version); comparison cells restyled by a comparison's `render:` or
  shared camera likewise, under compare/<id>/. A task is skipped when `tasks/<id>/task.json`
  holds the same key and every file it lists still has the recorded sha256, so a file from an
  interrupted run (all writes are temp + rename, task.json last) is never trusted.
- A lock file (`fcntl.flock`, released by the kernel even after kill -9) stops two runs writing one
  output folder; shards take it shared plus their own shard lock exclusively.
- `shard=(i, n)` (1-based) runs a deterministic share of the tasks: whole connected components of
  the dependency graph, balanced greedily by size; `merge=True` then builds pages and studies
  from all shards' outputs.

Output layout under `<out root>/<job output>/` is `Layout` below.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import errno
import fcntl
import hashlib
import json
import os
import platform
import sys
import time
import traceback
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np

import flowcore
from flowcore.base.errors import FlowreelError, InputError, OutputError
from flowcore.base.sources import code_hash
from flowcore.batch.jobs import Job, PlannedTask, SkeletonRef, safe_output_path
from flowcore.batch.character import character_from_arrays, motion_file_arrays

KEY_VERSION = 1
MODEL_KINDS = ("generate", "edit", "retarget", "edit_retarget")


# --------------------------------------------------------------------------------------------------
# Layout
# --------------------------------------------------------------------------------------------------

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


# --------------------------------------------------------------------------------------------------
# Hashing, atomic JSON, code versions
# --------------------------------------------------------------------------------------------------

def _canonical(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str).encode()


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


_FILE_HASHES: dict[tuple[str, int, int], str] = {}


def sha256_file(path: str | Path) -> str:
    """sha256 of a file's bytes (memoised on path, size and mtime within this process)."""
    p = Path(path)
    st = p.stat()
    k = (str(p.resolve()), st.st_size, st.st_mtime_ns)
    if k not in _FILE_HASHES:
        h = hashlib.sha256()
        with open(p, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
        _FILE_HASHES[k] = h.hexdigest()
    return _FILE_HASHES[k]


def write_json_atomic(path: str | Path, obj: Any) -> None:
    from flowcore.base.atomic import atomic_write_text

    atomic_write_text(path, json.dumps(obj, indent=1, default=str) + "\n")


def _tree_hash(root: Path, patterns: Sequence[str], exclude: set[str]) -> str:
    h = hashlib.sha256()
    for pat in patterns:
        for f in sorted(root.glob(pat)):
            if f.name in exclude or not f.is_file():
                continue
            h.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()[:16]


# What shapes a cached result (flowcore.base.sources follows their imports): the model tasks run
# flowcore.model.api (import tasks: the motion loader and the floor check); render tasks run
# render_task below, i.e. the renderer package and the Motion -> Character bridge.
MODEL_CODE = ("flowcore.model.api", "flowcore.motion.motion", "flowcore.motion.grounding")
MODEL_DATA = ("flowcore/motion/topologies/*.yaml",)
RENDER_CODE = ("renderer", "renderer.api", "renderer.skinning", "renderer.settings", "renderer.camera",
               "flowcore.batch.character")


def code_versions() -> dict[str, str]:
    """Versions that enter cache keys: the model code (the import closure of what makes a motion) and
    the render code (the closure of what makes pixels). Pages, the CLI, jobs, training, evaluation and
    test-only modules are outside both closures, so editing them never invalidates motions or videos."""
    return {"flowreel": flowcore.__version__, "model_code": code_hash(MODEL_CODE, MODEL_DATA),
            "render_code": code_hash(RENDER_CODE)}


# --------------------------------------------------------------------------------------------------
# Executor interface
# --------------------------------------------------------------------------------------------------

@dataclass
class TaskRequest:
    """What a model-task callable receives.

    task.params holds the resolved parameters (prompt, seed, steps, solver, w_*, tau_min, frames or
    seconds, ...); task.skeleton the skeleton (generate) or target skeleton (retarget kinds) as a
    SkeletonRef (default | preset | bvh | character). `source` is the input motion for edit and
    retarget kinds. `progress(step, total)` may be called for a per-task progress bar.
    """

    task: PlannedTask
    source: Any | None  # flowcore.motion.motion.Motion
    model: str  # "default" or an absolute checkpoint path
    progress: Callable[[int, int], None] | None = None


@dataclass
class Executor:
    """The model and render functions a run uses.

    model: task kind -> callable(TaskRequest) -> Motion (flowcore.model.api.TASKS).
    checkpoint_id: model ("default" or a path) -> a content id (e.g. sha256 of the weights), part of
        the cache key of every model task.
    render: a top-level (picklable) function(dict) -> dict run in worker processes; see render_task.
    """

    model: Mapping[str, Callable[[TaskRequest], Any]]
    checkpoint_id: Callable[[str], str]
    render: Callable[[dict], dict] | None = None
    #: task kind -> callable(list of TaskRequest) -> list of Motion, one forward pass for tasks that
    #: share `batch_key` (same checkpoint, length and sampler settings); kinds without one run alone
    batch: Mapping[str, Callable[[Sequence[TaskRequest]], list[Any]]] = field(default_factory=dict)
    batch_key: Callable[[PlannedTask], Any] | None = None


def default_executor() -> Executor:
    """The model tasks of flowcore.model.api (`api_executor`) and the renderer (`render_task`).

    Without flowcore.model.api, jobs made only of `import` tasks still run; model tasks fail with a
    message saying what is missing."""
    try:
        return api_executor()
    except ImportError as exc:
        reason = f"the model API is not available ({exc})"

        def no_model(model: str) -> str:
            raise FlowreelError(reason)

        return Executor(model={}, checkpoint_id=no_model, render=render_task)


def api_executor() -> Executor:
    """Adapter from planned tasks to flowcore.model.api: one `Engine` (model + text encoder) per
    checkpoint, loaded on first use and reused by every task of the run; skeletons through
    `api.resolve_skeleton`; sources resampled to the model's fps. Parameter names follow the job
    schema (w_src/w_tgt are text weights, w_skel the skeleton weight on both branches)."""
    from flowcore.model import api

    engines: dict[str, Any] = {}

    def engine(model: str):
        if model not in engines:
            engines[model] = api.Engine.load(None if model == "default" else model)
        return engines[model]

    def checkpoint_id(model: str) -> str:
        from flowcore.model.checkpoint import MODEL_SIDECAR, MODEL_WEIGHTS, resolve_checkpoint_dir

        d = resolve_checkpoint_dir(api.DEFAULT_CHECKPOINT if model == "default" else model)
        return api.file_digest([d / MODEL_WEIGHTS, d / MODEL_SIDECAR])

    def skeleton(req: TaskRequest, eng):
        ref = req.task.skeleton
        if ref is None or ref.kind == "default":
            return eng.skeleton
        return api.resolve_skeleton(ref.name if ref.kind == "preset" else ref.path, eng.skeleton)

    def source(req: TaskRequest, eng):
        src = req.source
        return src.resampled(eng.fps) if abs(src.fps - eng.fps) > 1e-6 else src

    def common(p: dict) -> dict:
        return {"seed": p["seed"], "postprocess": p["postprocess"]}

    def generate(req: TaskRequest):
        e, p = engine(req.model), req.task.params
        return api.generate(e, p["prompt"], skeleton(req, e), frames=p.get("frames"), seconds=p.get("seconds"),
                            samples=1, solver=p["solver"], steps=p["steps"], w_text=p["w_text"],
                            w_skel=p["w_skel"], progress=req.progress, **common(p))[0]

    def edit(req: TaskRequest):
        e, p = engine(req.model), req.task.params
        return api.transport(e, source(req, e), p["source_prompt"], p["prompt"], None, p["tau_min"], p["steps"],
                             (p["w_skel"], p["w_src"]), (p["w_skel"], p["w_tgt"]), n_avg=p["n_avg"], task="edit",
                             progress=req.progress, **common(p))

    def retarget(req: TaskRequest):
        e, p = engine(req.model), req.task.params
        w = (p["w_skel"], p["w_text"])
        return api.transport(e, source(req, e), p["prompt"], p["prompt"], skeleton(req, e), p["tau_min"], p["steps"],
                             w, w, task="retarget", progress=req.progress, **common(p))

    def edit_retarget(req: TaskRequest):
        e, p = engine(req.model), req.task.params
        return api.transport(e, source(req, e), p["source_prompt"], p["prompt"], skeleton(req, e), p["tau_min"],
                             p["steps"], (p["w_skel"], p["w_src"]), (p["w_skel"], p["w_tgt"]), n_avg=p["n_avg"],
                             task="edit_retarget", progress=req.progress, **common(p))

    def generate_many(reqs: Sequence[TaskRequest]):
        e, p = engine(reqs[0].model), reqs[0].task.params
        ps = [r.task.params for r in reqs]
        return api.generate_batch(e, [q["prompt"] for q in ps], [skeleton(r, e) for r in reqs], [q["seed"] for q in ps],
                                  frames=p.get("frames"), seconds=p.get("seconds"), solver=p["solver"], steps=p["steps"],
                                  w_text=p["w_text"], w_skel=p["w_skel"], postprocess=p["postprocess"],
                                  progress=reqs[0].progress)

    def batch_key(t: PlannedTask):
        """Tasks with equal keys share one sampler run: all but prompt, skeleton and seed equal."""
        if t.kind != "generate":
            return None
        p = t.params
        return (t.kind, t.model or "default", p.get("frames"), p.get("seconds"), p["solver"], p["steps"],
                p["w_text"], p["w_skel"], p["postprocess"])

    tasks = {"generate": generate, "edit": edit, "retarget": retarget, "edit_retarget": edit_retarget}
    return Executor(model=tasks, checkpoint_id=checkpoint_id, render=render_task,
                    batch={"generate": generate_many}, batch_key=batch_key)


# --------------------------------------------------------------------------------------------------
# Render worker (runs in a separate process; loads arrays, calls the renderer)
# --------------------------------------------------------------------------------------------------

PAGE_CHECKER_CM = 50.0  # floor tile size of page renders (cm)


def hex_rgb(color: str | None) -> tuple[float, float, float] | None:
    """'#rrggbb' / '#rgb' / a colour name (validated by the job schema) -> an sRGB triple."""
    if not color:
        return None
    from renderer.settings import parse_color

    c = color.strip()
    if len(c) == 4 and c.startswith("#"):
        c = "#" + "".join(ch * 2 for ch in c[1:])
    return parse_color(c)


def render_settings(spec: Mapping[str, Any], distance: float | None = None, target_y: float | None = None) -> Any:
    """renderer.RenderSettings of a job's render dict (RenderSpec keys; absent new keys keep the
    renderer's defaults). The floor is always y = 0 with world-sized tiles (never moved to the lowest
    joint, never scaled with the figure), so a sunk, floating or small character shows as such.
    `distance` / `target_y` (cm) are a comparison row's shared camera; a `distance` in the spec wins."""
    import renderer

    d = spec.get("distance", "auto")
    kw: dict[str, Any] = {}
    if "azimuth" in spec:
        kw["azimuth_deg"] = float(spec["azimuth"])
    if "elevation" in spec:
        kw["elevation_deg"] = float(spec["elevation"])
    return renderer.RenderSettings(width=spec["width"], height=spec["height"], fps=spec.get("fps"),
                                   camera=spec["camera"], shadows=spec["shadows"], floor=spec["floor"],
                                   floor_y=0.0, checker_size=PAGE_CHECKER_CM,
                                   distance=float(d) if d not in (None, "auto") else distance,
                                   target_y=target_y, show_labels=bool(spec.get("labels", True)),
                                   show_frame_counter=bool(spec.get("counter", True)), **kw)


def render_task(req: dict) -> dict:
    """Render one task's motion with the renderer: video (H.264 MP4), poster (PNG of the frame
    `poster_frame` names, the frame the page's scrubber starts at) and filmstrip (poses over time in
    one PNG). Runs in worker processes.

    req: {"motion": npz path, "video": path or None (poster only), "poster": path or None,
          "filmstrip": path or None, "filmstrip_frames": int, "render": RenderSpec dict (with the
          resolved "color"), "label": str, "caption": str or None, optional "poster_frame" (wins over
          the spec's), "camera_distance" / "camera_target_y" (cm: a comparison row's shared camera)}.
    Returns {"files": [paths written], "seconds": float, "frames": int, "fps": float,
             "poster_frame": int or None, "notes": [...]}.
    """
    import renderer
    from renderer.api import poster_index

    t0 = time.perf_counter()
    a = motion_file_arrays(req["motion"])
    spec = dict(req["render"])
    settings = render_settings(spec, req.get("camera_distance"), req.get("camera_target_y"))
    if spec.get("style") == "mesh":  # skinned to the motion's rotations: needs the skeleton (flowcore)
        from flowcore.batch.character import motion_to_character
        from flowcore.motion.motion import load_motion
        from renderer.skinning import MeshBinding

        m = load_motion(req["motion"])
        binding = MeshBinding.from_mesh(spec["mesh"], m.skeleton.rest_positions(), list(m.skeleton.parents),
                                        mode="lbs", fit="bbox", up="auto")
        char = motion_to_character(m, label=req.get("label") or "", color=hex_rgb(spec.get("color")),
                                   style="mesh", mesh=binding)
    else:
        char = character_from_arrays(a, label=req.get("label") or "", color=hex_rgb(spec.get("color")),
                                     style=spec.get("style", "stick"))
    scene = renderer.Scene([char], caption=req.get("caption") or None)
    files: list[str] = []
    notes: list[str] = []
    if req.get("video"):
        res = renderer.render_video(scene, settings, req["video"])
        files.append(req["video"])
        n, fps, notes = int(res.frames), float(res.fps), list(res.notes)
    else:
        with renderer.FrameStream(scene, settings) as fs:
            n, fps = int(fs.n_frames), float(fs.fps)
    k = None
    if req.get("poster"):
        k = poster_index(req.get("poster_frame", spec.get("poster_frame", "first")), n)
        renderer.render_poster(scene, settings, req["poster"], frame=k)
        files.append(req["poster"])
    if req.get("filmstrip") and req.get("filmstrip_frames", 0) > 0:
        strip = settings.replace(height=min(settings.height, 320), width=min(settings.width, 320))
        renderer.render_filmstrip(char, strip, req["filmstrip"], n_poses=int(req["filmstrip_frames"]))
        files.append(req["filmstrip"])
    return {"files": files, "seconds": time.perf_counter() - t0, "frames": n, "fps": fps, "poster_frame": k,
            "notes": notes}


# --------------------------------------------------------------------------------------------------
# Metrics (plain numpy on positions/contacts: cheap, shown on pages)
# --------------------------------------------------------------------------------------------------

def motion_metrics(positions: np.ndarray, contacts: np.ndarray | None, fps: float,
                   foot_joints: Sequence[int] | None = None) -> dict[str, float]:
    """Frames, seconds, root travel (cm), mean root speed (cm/s), mean joint acceleration
    (cm/s^2, a jitter indicator), contact fraction, and foot skate: mean horizontal speed (cm/s) of
    the heel/toe joints on frames where they are in contact (foot_joints = [L heel(ankle), L toe,
    R heel(ankle), R toe] indices matching the contact columns)."""
    p = np.asarray(positions, np.float64)
    T = len(p)
    out: dict[str, float] = {"frames": float(T), "seconds": T / fps}
    root = p[:, 0]
    step = np.linalg.norm(np.diff(root[:, [0, 2]], axis=0), axis=-1)
    out["root travel (cm)"] = float(step.sum())
    out["root speed (cm/s)"] = float(step.mean() * fps) if T > 1 else 0.0
    if T > 2:
        acc = np.linalg.norm(np.diff(p, n=2, axis=0), axis=-1) * fps * fps
        out["joint accel (cm/s²)"] = float(acc.mean())
    if contacts is not None and len(contacts) == T:
        c = np.asarray(contacts, bool)
        out["contact fraction"] = float(c.mean())
        if foot_joints is not None and T > 1:
            v = np.linalg.norm(np.diff(p[:, list(foot_joints)][:, :, [0, 2]], axis=0), axis=-1) * fps
            on = c[1:] & c[:-1]
            out["foot skate (cm/s)"] = float(v[on].mean()) if on.any() else 0.0
    return out


# --------------------------------------------------------------------------------------------------
# Locks and shards
# --------------------------------------------------------------------------------------------------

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


def _output_error(exc: OSError, where: Path, doing: str) -> OutputError:
    """An OSError met while writing outputs as one line naming the file (or folder) and the cause."""
    path = exc.filename or where
    reason = exc.strerror or str(exc)
    hint = {errno.ENOSPC: "; free some space and run again (finished tasks are kept)",
            errno.EROFS: "; choose a writable output root with --out-root",
            errno.EACCES: "; choose a writable output root with --out-root",
            errno.EPERM: "; choose a writable output root with --out-root",
            errno.EDQUOT: "; free some space and run again (finished tasks are kept)"}.get(exc.errno, "")
    return OutputError(f"cannot write ({doing}): {reason}{hint}", path)


def _check_writable(root: Path) -> None:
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
        raise _output_error(exc, root, "the output folder") from None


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


def parse_shard(text: str) -> tuple[int, int]:
    """'i/n' with 1 <= i <= n (1-based, like cluster array indices)."""
    try:
        i_s, n_s = text.split("/")
        i, n = int(i_s), int(n_s)
    except ValueError:
        raise InputError(f"--shard expects i/n such as 1/4, got {text!r}") from None
    if not (n >= 1 and 1 <= i <= n):
        raise InputError(f"--shard {text}: expected 1 <= i <= n (shards are numbered from 1)")
    return i, n


def shard_assignment(job: Job, n: int) -> dict[str, int]:
    """Task id -> shard (1..n). Tasks linked by sources stay together (connected components);
    components go, largest first (ties by first id), to the least-loaded shard. Deterministic."""
    parent: dict[str, str] = {t: t for t in job.tasks}

    def find(x: str) -> str:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for t in job.tasks.values():
        for d in t.deps:
            parent[find(t.id)] = find(d)
    comps: dict[str, list[str]] = {}
    for tid in job.tasks:
        comps.setdefault(find(tid), []).append(tid)
    order = sorted(comps.values(), key=lambda c: (-len(c), c[0]))
    load = [0] * n
    out: dict[str, int] = {}
    for comp in order:
        k = min(range(n), key=lambda s: (load[s], s))
        load[k] += len(comp)
        for tid in comp:
            out[tid] = k + 1
    return out


# --------------------------------------------------------------------------------------------------
# The run
# --------------------------------------------------------------------------------------------------

@dataclass
class TaskRecord:
    id: str
    status: str = "pending"  # done | cached | failed | blocked | missing | skipped
    error: str | None = None
    motion_key: str | None = None
    render_key: str | None = None
    model_s: float | None = None
    render_s: float | None = None
    frames: int | None = None  # motion frames and fps
    fps: float | None = None
    video_frames: int | None = None  # what the renderer wrote
    video_fps: float | None = None
    files: dict[str, str] = field(default_factory=dict)  # name -> sha256


@dataclass
class RunResult:
    out_dir: Path
    index: Path | None
    records: dict[str, TaskRecord]
    manifest: Path

    @property
    def ok(self) -> bool:
        return all(r.status in ("done", "cached", "skipped") for r in self.records.values())


class Runner:
    """One run of one job. See the module docstring."""

    def __init__(self, job: Job, out_root: str | Path, executor: Executor | None = None, jobs: int = 1,
                 force: Sequence[str] | None = None, shard: tuple[int, int] | None = None, merge: bool = False,
                 only: Sequence[str] | None = None, progress: bool | None = None, pages: bool = True,
                 batch_tasks: int | None = None):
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
        self._pool: cf.ProcessPoolExecutor | None = None  # render workers (jobs > 1), see _render_pool
        self._floors: dict[str, dict | None] = {}  # floor checks (flowcore.motion.grounding), per task
        self.records: dict[str, TaskRecord] = {t: TaskRecord(t) for t in job.tasks}
        for ids, what in ((force or [], "--force"), (only or [], "--only")):
            unknown = [i for i in ids if i not in job.tasks and i not in job.groups]
            if unknown:
                raise InputError(f"{what}: unknown task id(s) {', '.join(unknown)}", job.file)
        self.force_all = force is not None and len(force) == 0
        self.force = set(self._expand_ids(force or []))
        self.selected = self._select(only)

    # ---- selection
    def _expand_ids(self, ids: Sequence[str]) -> list[str]:
        out = []
        for i in ids:
            out.extend(self.job.groups.get(i, [i]) if i not in self.job.tasks else [i])
        return out

    def _select(self, only: Sequence[str] | None) -> list[str]:
        ids = list(self.job.tasks)
        if only:
            want: set[str] = set()
            stack = self._expand_ids(only)
            while stack:
                t = stack.pop()
                if t not in want:
                    want.add(t)
                    stack.extend(self.job.tasks[t].deps)
            ids = [t for t in ids if t in want]
        if self.shard is not None:
            assign = shard_assignment(self.job, self.shard[1])
            ids = [t for t in ids if assign[t] == self.shard[0]]
        return [] if self.merge else ids

    # ---- keys
    def checkpoint(self, model: str) -> str:
        if model not in self._ckpt:
            if self.executor is None:
                raise FlowreelError("no model executor available for model tasks")
            self._ckpt[model] = self.executor.checkpoint_id(model)
        return self._ckpt[model]

    @staticmethod
    def _skeleton_key(ref: SkeletonRef | None) -> Any:
        if ref is None:
            return None
        d = {"kind": ref.kind, "name": ref.name}
        if ref.kind == "bvh" and ref.path:
            d["sha256"] = sha256_file(ref.path)
        if ref.kind == "character":
            d["tpose_sha256"] = sha256_file(ref.tpose) if ref.tpose else None
            if ref.path:
                d["files"] = sorted(p.name for p in Path(ref.path).glob("*.bvh*"))[:50]
        return d

    def motion_key(self, t: PlannedTask) -> str:
        src: Any = None
        if t.source is not None:
            src = ({"task": self.records[t.source.task].motion_key} if t.source.task
                   else {"file_sha256": sha256_file(t.source.file)})
        ckpt = self.checkpoint(t.model) if t.uses_model else None  # baselines: no checkpoint in the key
        return sha256_bytes(_canonical({
            "v": KEY_VERSION, "kind": t.kind, "params": t.params, "source": src,
            "skeleton": self._skeleton_key(t.skeleton), "checkpoint": ckpt,
            "code": self.codes["model_code"] if t.kind in MODEL_KINDS or t.kind == "import" else None}))

    def render_key(self, t: PlannedTask, mkey: str, spec: Mapping[str, Any] | None = None) -> str:
        """Every input of a render: the motion, all render settings (style, colour, camera, text,
        poster frame, ...), the label and caption drawn, the render code and the page floor."""
        spec = t.render if spec is None else spec
        mesh = spec.get("mesh")
        if mesh:  # the mesh file's content, not only its path
            spec = {**spec, "mesh_sha256": sha256_file(mesh) if Path(mesh).is_file() else None}
        return sha256_bytes(_canonical({"v": KEY_VERSION, "motion": mkey, "render": spec,
                                        "label": _drawn_label(t, spec), "caption": _caption(t, spec),
                                        "code": self.codes["render_code"], "floor": [0.0, PAGE_CHECKER_CM]}))

    # ---- cache
    def _read_task_json(self, tid: str) -> dict | None:
        p = self.layout.task_json(tid)
        try:
            return json.loads(p.read_text())
        except (OSError, ValueError):
            return None

    def _verified(self, tid: str, files: Mapping[str, str]) -> bool:
        d = self.layout.task_dir(tid)
        for name, sha in files.items():
            f = d / name
            try:
                if not f.is_file() or sha256_file(f) != sha:
                    return False
            except OSError:
                return False
        return True

    def _motion_files(self, t: PlannedTask) -> list[str]:
        return ["motion.npz", "motion.bvh", "metrics.json"]

    def _render_files(self, t: PlannedTask) -> list[str]:
        r = t.render
        if not r.get("video", True):
            return []
        names = ["video.mp4"]
        if r.get("poster", True):
            names.append("poster.png")
        if r.get("filmstrip", 0) > 0:
            names.append("filmstrip.png")
        return names

    def _write_task_json(self, t: PlannedTask, rec: TaskRecord) -> None:
        if rec.status in ("done", "cached"):  # an error.txt of an earlier failed run is stale now
            with contextlib.suppress(FileNotFoundError):
                self.layout.error_txt(t.id).unlink()
        try:
            self._write_task_json_file(t, rec)
        except OSError as exc:  # disk full while recording: the task failed, the run goes on
            if exc.errno not in (errno.ENOSPC, errno.EDQUOT, errno.EROFS):
                raise
            self._fail(t, rec, exc, phase="write")

    def _write_task_json_file(self, t: PlannedTask, rec: TaskRecord) -> None:
        write_json_atomic(self.layout.task_json(t.id), {
            "format": "flowreel-task", "version": 1, "id": t.id, "kind": t.kind, "group": t.group,
            "label": t.label, "method": t.method, "spec": t.spec(), "status": rec.status,
            "motion_key": rec.motion_key, "render_key": rec.render_key, "files": rec.files,
            "frames": rec.frames, "fps": rec.fps, "video_frames": rec.video_frames, "video_fps": rec.video_fps,
            "model_s": rec.model_s, "render_s": rec.render_s,
            "code": self.codes, "checkpoint": self._ckpt.get(t.model) if t.model else None,
            "written": datetime.now(timezone.utc).isoformat(timespec="seconds")})

    # ---- model phase
    def _load_motion(self, tid: str):
        from flowcore.motion.motion import Motion

        if tid not in self._motions:
            if len(self._motions) > 16:
                self._motions.pop(next(iter(self._motions)))
            self._motions[tid] = Motion.load(self.layout.motion_npz(tid))
        return self._motions[tid]

    def _make_motion(self, t: PlannedTask, bar) -> Any:
        from flowcore.motion.motion import Motion, load_motion, require_frames

        if t.id in self._batched:  # made in a batch with an earlier task (_prefetch)
            m, self._batch_share[t.id] = self._batched.pop(t.id)
            return m

        if t.kind == "import":
            topo = t.params.get("topology")
            kwargs: dict[str, Any] = {}
            if topo is None:
                kwargs["topology"] = "flowreel22"
            elif topo.endswith((".yaml", ".yml")):
                kwargs["topology_map"] = topo
            elif topo != "full":
                kwargs["topology"] = topo
            if not str(t.source.file).endswith(".npz"):  # BVH up axis (a .npz is Y-up by format)
                kwargs["up"] = t.params.get("up", "auto")
            return self._crop(t, require_frames(load_motion(t.source.file, **kwargs), t.source.file))
        source = self._load_motion(t.source.task) if (t.source and t.source.task) else None
        if t.source and t.source.file:
            source = require_frames(load_motion(t.source.file, topology="flowreel22"), t.source.file)
        if source is not None:
            source = self._crop(t, source)
        if not t.uses_model:
            return self._baseline(t, source)
        if self.executor is None or t.kind not in self.executor.model:
            raise FlowreelError(f"no model function for task kind '{t.kind}' (flowcore.model.api.TASKS)")

        def progress(step: int, total: int) -> None:
            if bar is not None:
                bar.set_postfix_str(f"{t.id} step {step}/{total}")

        return self.executor.model[t.kind](TaskRequest(task=t, source=source, model=t.model or "default",
                                                       progress=progress))

    def _crop(self, t: PlannedTask, m: Any) -> Any:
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
            raise InputError(f"task '{t.id}': cannot crop its source {src}: {text}", self.job.file,
                             t.where.line if t.where else None) from None

    def _baseline(self, t: PlannedTask, source: Any) -> Any:
        """A model-free retarget (flowcore.motion.baselines: copy, copy_ik). Preset targets scale the
        checkpoint's default skeleton, read from its JSON sidecar, as `flow` retargets do, so the two
        sit on the same target; the weights are never loaded."""
        from flowcore.motion import baselines

        target = _baseline_target(t.skeleton, t.model or "default")
        m = baselines.baseline_retarget(t.params["method"], source, target)
        m.meta["method"] = t.params["method"]
        return m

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
        write_json_atomic(self.layout.metrics(t.id), motion_metrics(pos, m.contacts, m.fps, foot))
        self._motions[t.id] = m
        rec.model_s = time.perf_counter() - t0 + self._batch_share.pop(t.id, 0.0)
        rec.frames, rec.fps = m.n_frames, m.fps
        rec.files = {n: sha256_file(self.layout.task_dir(t.id) / n) for n in self._motion_files(t)}

    # ---- render phase
    def _render_request(self, t: PlannedTask, spec: Mapping[str, Any] | None = None) -> dict:
        lay = self.layout
        r = dict(t.render if spec is None else spec)
        return {"motion": str(lay.motion_npz(t.id)), "video": str(lay.video(t.id)),
                "poster": str(lay.poster(t.id)) if r.get("poster", True) else None,
                "filmstrip": str(lay.filmstrip(t.id)) if r.get("filmstrip", 0) > 0 else None,
                "filmstrip_frames": r.get("filmstrip", 0), "render": r, "label": _drawn_label(t, r),
                "caption": _caption(t, r)}

    def _finish_render(self, t: PlannedTask, rec: TaskRecord, result: dict) -> None:
        rec.render_s = float(result.get("seconds", 0.0))
        rec.video_frames, rec.video_fps = result.get("frames"), result.get("fps")
        for n in self._render_files(t):
            rec.files[n] = sha256_file(self.layout.task_dir(t.id) / n)

    # ---- main
    def run(self) -> RunResult:
        from tqdm import tqdm

        lay = self.layout
        _check_writable(lay.root)
        started = datetime.now(timezone.utc)
        t_start = time.perf_counter()
        with run_lock(lay, self.shard):
            self._remove_stale_temps()
            bar = tqdm(total=len(self.selected) * 2, desc=f"{self.job.name}", unit="step",
                       disable=(not self.progress) if self.progress is not None else None, file=sys.stderr)
            pending: dict[cf.Future, tuple[PlannedTask, TaskRecord]] = {}
            try:
                for tid in self.selected:
                    t = self.job.tasks[tid]
                    rec = self.records[tid]
                    blocked = [d for d in t.deps if self.records[d].status not in ("done", "cached")]
                    if blocked:
                        rec.status, rec.error = "blocked", f"needs {', '.join(blocked)}"
                        bar.update(2)
                        continue
                    try:
                        self._prefetch(t, bar)
                        self._model_step(t, rec, bar)
                    except KeyboardInterrupt:
                        raise
                    except Exception as exc:  # noqa: BLE001 - recorded per task, the run goes on
                        self._fail(t, rec, exc)
                        bar.update(2)
                        continue
                    bar.update(1)
                    if not self._render_needed(t, rec):
                        self._write_task_json(t, rec)
                        bar.update(1)
                        continue
                    if self.executor is None or self.executor.render is None:
                        self._fail(t, rec, FlowreelError("no renderer available"))
                        bar.update(1)
                        continue
                    req = self._render_request(t)
                    if self.jobs > 1:
                        pending[self._render_pool().submit(self.executor.render, req)] = (t, rec)
                        self._collect(pending, bar, block=False)
                    else:
                        self._render_inline(t, rec, req, bar)
                self._collect(pending, bar, block=True)
            except BaseException:
                self._close_pool(cancel=True)
                raise
            finally:
                bar.close()
            self._load_unselected()
            index = None
            try:
                if self.shard is None and self.pages:
                    # comparison-row renders go to the render workers first; the study clips are
                    # composed meanwhile, then the pages wait for the renders
                    renders = self._prerender_rows()
                    self.build_studies()
                    for f in renders:
                        with contextlib.suppress(Exception):
                            f.result()
                    index = self.build_pages()
                manifest = self._manifest(started, time.perf_counter() - t_start)
            except OSError as exc:  # disk full, folder made read-only meanwhile: one line, naming the file
                raise _output_error(exc, lay.root, "writing pages, studies and run.json") from None
            finally:
                self._close_pool(cancel=sys.exc_info()[0] is not None)
        return RunResult(out_dir=lay.root, index=index, records=self.records, manifest=manifest)

    def _cache_hit(self, t: PlannedTask, motion_key: str) -> dict | None:
        """The task's stored manifest when its motion is cached under `motion_key` and its files
        are intact (and the task is not forced), else None."""
        old = self._read_task_json(t.id)
        names = self._motion_files(t)
        if (not (self.force_all or t.id in self.force) and old and old.get("motion_key") == motion_key
                and all(n in old.get("files", {}) for n in names)
                and self._verified(t.id, {n: old["files"][n] for n in names})):
            return old
        return None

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

    def _model_step(self, t: PlannedTask, rec: TaskRecord, bar) -> None:
        rec.motion_key = self.motion_key(t)
        old = self._cache_hit(t, rec.motion_key)
        if old is not None:
            names = self._motion_files(t)
            rec.status = "cached"
            rec.files = {n: old["files"][n] for n in names}
            rec.frames, rec.fps, rec.model_s = old.get("frames"), old.get("fps"), old.get("model_s")
            rec.render_key = self.render_key(t, rec.motion_key)
            rnames = self._render_files(t)
            if (old.get("render_key") == rec.render_key and all(n in old["files"] for n in rnames)
                    and self._verified(t.id, {n: old["files"][n] for n in rnames})):
                rec.files.update({n: old["files"][n] for n in rnames})
                rec.render_s = old.get("render_s")
                rec.video_frames, rec.video_fps = old.get("video_frames"), old.get("video_fps")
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

    def _render_needed(self, t: PlannedTask, rec: TaskRecord) -> bool:
        if not self._render_files(t):
            return False
        if rec.render_key is not None:  # cached render still valid
            return False
        return True

    def _render_inline(self, t: PlannedTask, rec: TaskRecord, req: dict, bar) -> None:
        try:
            result = self.executor.render(req)
            self._finish_render(t, rec, result)
            rec.render_key = self.render_key(t, rec.motion_key)
            if rec.status == "cached":
                rec.status = "done"
        except KeyboardInterrupt:
            raise
        except Exception as exc:  # noqa: BLE001
            self._fail(t, rec, exc, phase="render")
        self._write_task_json(t, rec)
        bar.update(1)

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

    def _collect(self, pending: dict, bar, block: bool) -> None:
        if not pending:
            return
        done, _ = cf.wait(list(pending), timeout=None if block else 0,
                          return_when=cf.ALL_COMPLETED if block else cf.FIRST_COMPLETED)
        for fut in done:
            t, rec = pending.pop(fut)
            try:
                result = fut.result()
                self._finish_render(t, rec, result)
                rec.render_key = self.render_key(t, rec.motion_key)
                if rec.status == "cached":
                    rec.status = "done"
            except Exception as exc:  # noqa: BLE001
                self._fail(t, rec, exc, phase="render")
            self._write_task_json(t, rec)
            bar.update(1)

    def _fail(self, t: PlannedTask, rec: TaskRecord, exc: BaseException, phase: str = "model") -> None:
        rec.status = "failed"
        if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EROFS):
            exc = _output_error(exc, self.layout.task_dir(t.id), f"writing the outputs of task {t.id}")
        msg = str(exc) if isinstance(exc, FlowreelError) else f"{type(exc).__name__}: {exc}"
        rec.error = f"{phase}: {msg}"
        try:
            from renderer.report import write_text_atomic

            write_text_atomic(self.layout.error_txt(t.id),
                              rec.error + "\n\n" + "".join(traceback.format_exception(exc)))
        except OSError:
            pass
        with contextlib.suppress(FileNotFoundError):
            self.layout.task_json(t.id).unlink()
        print(f"flowreel run: task {t.id} failed ({rec.error})", file=sys.stderr)

    def _load_unselected(self) -> None:
        """Records of tasks this run did not touch (other shards, --only, --merge) from task.json."""
        for tid, rec in self.records.items():
            if rec.status != "pending":
                continue
            old = self._read_task_json(tid)
            t = self.job.tasks[tid]
            if old is None:
                rec.status = "missing"
                continue
            if _canonical(old.get("spec")) != _canonical(t.spec()):
                rec.status, rec.error = "missing", "outputs are from an older version of this task"
                continue
            names = self._motion_files(t) + self._render_files(t)
            if all(n in old.get("files", {}) for n in names) and self._verified(tid, {n: old["files"][n] for n in names}):
                rec.status = "cached"
                rec.files = dict(old["files"])
                rec.motion_key, rec.render_key = old.get("motion_key"), old.get("render_key")
                rec.frames, rec.fps = old.get("frames"), old.get("fps")
                rec.model_s, rec.render_s = old.get("model_s"), old.get("render_s")
                rec.video_frames, rec.video_fps = old.get("video_frames"), old.get("video_fps")
            else:
                rec.status = "missing"

    # ---- pages
    def _clip(self, tid: str | None, page_dir: Path, shared: tuple[Path | None, Path | None] | None = None,
              spec: Mapping[str, Any] | None = None):
        from renderer import report

        if tid is None:
            return None
        t = self.job.tasks[tid]
        rec = self.records[tid]
        rel = lambda p: report.relpath(p, page_dir)  # noqa: E731
        has = lambda n: n in rec.files  # noqa: E731
        if rec.status not in ("done", "cached"):
            return report.Clip(label=t.label, kind=t.kind, note=f"{rec.status}: {rec.error or ''}".strip(": "))
        metrics = {}
        with contextlib.suppress(OSError, ValueError):
            metrics = {k: v for k, v in json.loads(self.layout.metrics(tid).read_text()).items()
                       if k not in ("frames",)}
        params = {k: v for k, v in t.params.items() if k not in ("prompt", "source_prompt") and v is not None}
        if t.skeleton is not None:
            params["skeleton" if t.kind == "generate" else "target"] = t.skeleton.name
        links = {"BVH": rel(self.layout.motion_bvh(tid)), "npz": rel(self.layout.motion_npz(tid)),
                 "metrics": rel(self.layout.metrics(tid))}
        if has("video.mp4"):
            links = {"MP4": rel(self.layout.video(tid)), **links}
        vfps, vframes = self._video_length(tid, spec)
        floor = self._floor(tid)
        if floor is not None:
            metrics = {**metrics, "floor offset (cm)": floor["offset_cm"]}
        video = self.layout.video(tid) if has("video.mp4") else None
        poster = self.layout.poster(tid) if has("poster.png") else None
        if shared is not None:  # the comparison row's render (shared camera, page styling or poster frame)
            video, poster = shared[0] or video, shared[1]
        motion3d = None  # joints for the page's 3D viewer (renderer/report.py writes them beside the page)
        if has("motion.npz"):
            with contextlib.suppress(OSError, ValueError, KeyError):
                a = motion_file_arrays(self.layout.motion_npz(tid))
                motion3d = report.Motion3D(positions=a["positions"], parents=a["parents"], fps=float(a["fps"]),
                                           joint_names=[str(n) for n in a.get("joint_names", [])] or None,
                                           color=hex_rgb((spec or t.render).get("color")))
        return report.Clip(
            label=t.label, kind=t.kind, fps=vfps, frames=int(vframes),
            video=rel(video) if video else None, poster=rel(poster) if poster else None,
            filmstrip=rel(self.layout.filmstrip(tid)) if has("filmstrip.png") else None,
            prompt=t.params.get("prompt") or None, source_prompt=t.params.get("source_prompt"),
            params=params, metrics=metrics, links=links,
            warnings=[floor["warning"]] if floor and floor["warning"] else [], motion3d=motion3d)

    def _floor(self, tid: str) -> dict | None:
        """The floor check of a finished task's motion (flowcore.motion.grounding), computed once per run."""
        if tid not in self._floors:
            self._floors[tid] = None
            if self.records[tid].status in ("done", "cached") and "motion.npz" in self.records[tid].files:
                from flowcore.motion.grounding import floor_check

                with contextlib.suppress(OSError, ValueError, KeyError):
                    a = motion_file_arrays(self.layout.motion_npz(tid))
                    self._floors[tid] = floor_check(a["positions"], a.get("contacts"), a.get("contact_joints"))
        return self._floors[tid]

    def _video_length(self, tid: str, spec: Mapping[str, Any] | None = None) -> tuple[float, int]:
        """(fps, frames) of a task's video, or of its render with `spec` (a comparison's fps)."""
        t, rec = self.job.tasks[tid], self.records[tid]
        if spec is not None and spec.get("fps") != t.render.get("fps"):
            vfps = float(spec.get("fps") or rec.fps or 30.0)
            return vfps, int(round((rec.frames or 0) * vfps / (rec.fps or vfps)))
        vfps = float(rec.video_fps or t.render.get("fps") or rec.fps or 30.0)
        return vfps, int(rec.video_frames or round((rec.frames or 0) * vfps / (rec.fps or vfps)))

    def _cell_spec(self, c, tid: str) -> dict:
        """A comparison cell's render dict: the task's, with the comparison's `render:` keys over it
        (its `colors` entry for the task's method replaces the task's colour)."""
        from flowcore.batch.jobs import merge_render

        t = self.job.tasks[tid]
        over = dict(getattr(c, "render", None) or {})
        colors = over.pop("colors", None) or {}
        spec = merge_render(t.render, over)
        if t.method in colors:
            spec["color"] = colors[t.method]
        return spec

    def _row_renders(self, c, r: int, cells: Sequence[str | None], used: set[Path],
                     pending: list[dict] | None = None
                     ) -> tuple[dict[int, tuple[Path | None, Path | None]], dict[int, dict], int]:
        """Renders of a comparison row under compare/<comparison id>/, cached by content: with
        `camera: shared` every cell again with one camera distance and height (so size differences
        between the characters show; cells keep their own video when fewer than two cells have one
        or their frame sizes differ), a cell whose comparison styling differs from its task's, and
        posters of the row's start frame where a task's own poster shows another frame.
        Returns ({cell: (video or None = the task's own, poster)}, {cell: render dict}, start frame),
        the start frame being the row's `poster_frame` (the page's scrubber and counter start there).
        With `pending` a list, the renders still missing are appended to it instead of being made
        (`_prerender_rows` makes them in worker processes)."""
        from renderer.api import poster_index
        from renderer.camera import shared_framing

        ok = [(k, tid) for k, tid in enumerate(cells) if tid and self.records[tid].status in ("done", "cached")
              and "video.mp4" in self.records[tid].files]
        specs = {k: self._cell_spec(c, tid) for k, tid in ok}
        if not ok:
            return {}, specs, 0
        lengths = {k: self._video_length(tid, specs[k])[1] for k, tid in ok}
        start = poster_index(specs[ok[0][0]].get("poster_frame", "first"), max(lengths.values()))
        sizes = {(specs[k]["width"], specs[k]["height"]) for k, _ in ok}
        dist = ty = None
        if getattr(c, "camera", "shared") == "shared" and len(ok) >= 2 and len(sizes) == 1:
            arrays = {tid: motion_file_arrays(self.layout.motion_npz(tid)) for _, tid in ok}
            spec0 = specs[ok[0][0]]
            w, h = next(iter(sizes))
            settings = render_settings(spec0)
            dist, ty = shared_framing([a["positions"] for a in arrays.values()], float(arrays[ok[0][1]]["fps"]),
                                      settings, 0.0, w, h)
            dist, ty = round(dist, 2), round(ty, 2)
        out: dict[int, tuple[Path | None, Path | None]] = {}
        for k, tid in ok:
            t, rec = self.job.tasks[tid], self.records[tid]
            spec = specs[k]
            want = min(start, max(lengths[k] - 1, 0))
            own = "poster.png" in rec.files and poster_index(t.render.get("poster_frame", "first"),
                                                              rec.video_frames or lengths[k]) == want
            restyled = dist is not None or spec != t.render
            if not restyled and (own or not spec.get("poster", True)):
                continue  # the task's own video and poster show what the row shows
            key = sha256_bytes(_canonical([self.render_key(t, rec.motion_key or "", spec), dist, ty, want]))[:16]
            video = self.layout._p("compare", c.id, f"r{r}-c{k}-{key}.mp4") if restyled else None
            poster = (self.layout._p("compare", c.id, f"r{r}-c{k}-{key}.png") if spec.get("poster", True)
                      else None)
            if not ((video is None or video.is_file()) and (poster is None or poster.is_file())):
                req = {**self._render_request(t, spec), "video": str(video) if video else None,
                       "poster": str(poster) if poster else None, "poster_frame": want,
                       "filmstrip": None, "filmstrip_frames": 0, "camera_distance": dist, "camera_target_y": ty}
                if pending is not None:
                    pending.append(req)
                    continue
                try:
                    render_task(req)
                except Exception as exc:  # noqa: BLE001 - the cell falls back to the task's own video
                    print(f"flowreel run: comparison {c.id} row {r + 1}: render of {tid} for the page failed "
                          f"({exc}); showing its own video", file=sys.stderr)
                    continue
            used.update(p for p in (video, poster) if p is not None)
            out[k] = (video, poster)
        return out, specs, start

    def _render_pool(self) -> cf.ProcessPoolExecutor:
        """The run's render workers (`jobs` processes, spawned once, used by the task renders and
        the comparison-row renders; closed at the end of `run`)."""
        if self._pool is None:
            import multiprocessing as mp

            self._pool = cf.ProcessPoolExecutor(max_workers=self.jobs, mp_context=mp.get_context("spawn"))
        return self._pool

    def _close_pool(self, cancel: bool = False) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=not cancel, cancel_futures=cancel)
            self._pool = None

    def _prerender_rows(self) -> list[cf.Future]:
        """With render workers (`jobs` > 1), start every comparison row's missing renders on them
        (futures). A render that fails there is retried inline by `_row_renders`, which reports it."""
        if self.jobs <= 1 or self.executor is None or self.executor.render is None:
            return []
        reqs: list[dict] = []
        for c in self.job.comparisons:
            for r, (_, cells) in enumerate(c.rows):
                self._row_renders(c, r, cells, set(), pending=reqs)
        return [self._render_pool().submit(self.executor.render, q) for q in reqs]

    def build_pages(self) -> Path:
        """Index page and one page per comparison (plots are cached by content)."""
        from renderer import report

        lay = self.layout
        report.copy_assets(lay.assets)
        links = []
        used_plots: set[str] = set()
        used_rows: set[Path] = set()
        for c in self.job.comparisons:
            page_path = lay.compare_page(c.id)
            rows = []
            for r, (label, cells) in enumerate(c.rows):
                row, specs, start = self._row_renders(c, r, cells, used_rows)
                clips = [self._clip(tid, page_path.parent, row.get(k), specs.get(k)) for k, tid in enumerate(cells)]
                plots = []
                ok = [tid for tid in cells if tid and self.records[tid].status in ("done", "cached")]
                if c.plots and ok:
                    key = sha256_bytes(_canonical([c.plots, [(tid, self.records[tid].motion_key,
                                                              self.job.tasks[tid].label) for tid in ok]]))[:12]
                    name = f"{c.id}-r{r}-{key}"
                    arrays = []
                    for tid in ok:
                        a = motion_file_arrays(lay.motion_npz(tid))
                        arrays.append((self.job.tasks[tid].label, a["positions"], a.get("contacts"), float(a["fps"])))
                    existing = {k: lay.plots / f"{name}-{k}.png" for k in c.plots}
                    if all(p.is_file() for p in existing.values()):
                        titles = {"contacts": "Foot contacts", "trajectory": "Root trajectory", "speed": "Joint speed"}
                        plots = [report.Plot(titles[k], report.relpath(p, page_path.parent), titles[k])
                                 for k, p in existing.items()]
                    else:
                        plots = report.row_plots(lay.plots, page_path.parent, name, arrays, c.plots)
                    used_plots |= {Path(p.src).name for p in plots}
                rows.append(report.Row(label=label, clips=clips, plots=plots, start=start))
            page = report.ComparisonPage(title=c.title, columns=c.columns, rows=rows, description=c.description,
                                         job_title=self.job.title, index_href="../index.html",
                                         shared_camera=getattr(c, "camera", "shared") == "shared")
            report.write_comparison_page(page_path, page, assets="../assets")
            n_missing = sum(1 for _, cells in c.rows for tid in cells
                            if tid and self.records[tid].status not in ("done", "cached"))
            links.append(report.IndexLink(c.title, report.relpath(page_path, lay.root),
                                          f"{len(c.rows)} row(s)" + (f", {n_missing} missing" if n_missing else "")))
        if lay.plots.is_dir():  # drop plots no page refers to any more
            for p in lay.plots.glob("*.png"):
                if p.name not in used_plots:
                    p.unlink()
        for c in self.job.comparisons:  # ... and shared-camera row renders
            d = lay._p("compare", c.id)
            for p in (d.glob("r*-c*-*.*") if d.is_dir() else []):
                if p not in used_rows:
                    p.unlink()
        studies = []
        for s in self.job.studies:
            d = lay.study_dir(s.id)
            studies.append(report.IndexLink(s.title, report.relpath(d / "participant" / "index.html", lay.root),
                                            f"{len(s.items)} item(s), {s.sets} set(s); key in "
                                            f"{report.relpath(d / 'private', lay.root)}/ (keep private)"))
        tasks = []
        for tid, t in self.job.tasks.items():
            rec = self.records[tid]
            rel = lambda p: report.relpath(p, lay.root)  # noqa: E731
            tl = {}
            if "video.mp4" in rec.files:
                tl["MP4"] = rel(lay.video(tid))
            if "motion.bvh" in rec.files:
                tl.update({"BVH": rel(lay.motion_bvh(tid)), "npz": rel(lay.motion_npz(tid)),
                           "metrics": rel(lay.metrics(tid))})
            status = rec.status + (f": {rec.error}" if rec.error else "")
            secs = None if rec.model_s is None and rec.render_s is None else (rec.model_s or 0) + (rec.render_s or 0)
            floor = self._floor(tid)
            tasks.append(report.IndexTask(id=tid, kind=t.kind, label=t.label, method=t.method,
                                          prompt=t.params.get("prompt") or None, status=status,
                                          poster=rel(lay.poster(tid)) if "poster.png" in rec.files else None,
                                          links=tl, seconds=secs,
                                          warnings=[floor["warning"]] if floor and floor["warning"] else []))
        counts: dict[str, int] = {}
        for rec in self.records.values():
            counts[rec.status] = counts.get(rec.status, 0) + 1
        info = {"flowreel": flowcore.__version__, "job file": str(self.job.file),
                "tasks": ", ".join(f"{v} {k}" for k, v in sorted(counts.items())),
                "model code": self.codes["model_code"], "render code": self.codes["render_code"],
                "updated": datetime.now(timezone.utc).isoformat(timespec="seconds")}
        page = report.IndexPage(title=self.job.title, description=self.job.description, comparisons=links,
                                studies=studies, tasks=tasks, info=info)
        return report.write_index_page(lay.index, page)

    def build_studies(self) -> None:
        """Build each study's package unless its inputs are unchanged since the last build."""
        from flowcore.batch import study as S

        study_code = _tree_hash(Path(__file__).resolve().parent, ["study.py"], set()) + _tree_hash(
            Path(__file__).resolve().parents[2] / "templates", ["study_*.html", "assets/survey.js"], set())
        for s in self.job.studies:
            tids = sorted({t for it in s.items for t in (it.a, it.b, it.source) if t})
            bad = [t for t in tids if "motion.npz" not in self.records[t].files]
            if bad:
                print(f"flowreel run: study {s.id} not built: no motion for {', '.join(bad)}", file=sys.stderr)
                continue
            # Study clips are rendered from the motions with the study's own spec (never the task videos).
            spec = S.study_render_spec(self.job.defaults.render.model_dump(), s.render)
            key = sha256_bytes(_canonical([s.to_dict(), spec, [self.records[t].files["motion.npz"] for t in tids],
                                           study_code, self.codes["render_code"]]))
            d = self.layout.study_dir(s.id)
            stamp = d / "private" / "build.json"
            with contextlib.suppress(OSError, ValueError):
                if json.loads(stamp.read_text()).get("key") == key and (d / "participant" / "index.html").is_file():
                    continue
            S.build_study(s, {t: self.layout.motion_npz(t) for t in tids}, d, render=spec,
                          progress=bool(self.progress))
            write_json_atomic(stamp, {"key": key})

    # ---- manifest
    def _manifest(self, started: datetime, seconds: float) -> Path:
        versions = {"python": platform.python_version(), "platform": platform.platform(), "numpy": np.__version__}
        for mod in ("torch", "scipy", "pydantic", "jinja2", "matplotlib", "imageio_ffmpeg"):
            m = sys.modules.get(mod)
            if m is not None:
                versions[mod] = getattr(m, "__version__", "?")
        man = {
            "format": "flowreel-run", "version": 1, "job": self.job.name, "job_file": str(self.job.file),
            "job_sha256": sha256_file(self.job.file) if Path(self.job.file).is_file() else None,
            "started": started.isoformat(timespec="seconds"),
            "finished": datetime.now(timezone.utc).isoformat(timespec="seconds"), "seconds": seconds,
            "shard": list(self.shard) if self.shard else None, "merge": self.merge, "code": self.codes,
            "versions": versions, "checkpoints": self._ckpt,
            "tasks": {tid: {"status": r.status, "error": r.error, "seed": self.job.tasks[tid].params.get("seed"),
                            "motion_key": r.motion_key, "render_key": r.render_key, "files": r.files,
                            "model_s": r.model_s, "render_s": r.render_s, "floor": self._floor(tid)}
                      for tid, r in self.records.items() if r.status != "pending"},
            "resolved_job": self.job.to_dict(),
        }
        path = self.layout.shard_json(*self.shard) if self.shard else self.layout.run_json
        write_json_atomic(path, man)
        return path


def _caption(t: PlannedTask, spec: Mapping[str, Any]) -> str | None:
    """The caption drawn across a task's video: `caption: prompt` (default; nothing for an empty
    prompt), `label` (the task's label) or `none`."""
    mode = spec.get("caption", "prompt")
    if mode == "label":
        return t.label or None
    if mode == "none":
        return None
    return t.params.get("prompt") or None


def _drawn_label(t: PlannedTask, spec: Mapping[str, Any]) -> str:
    """The label drawn in a task's video ('' with `labels: false`)."""
    return t.label if spec.get("labels", True) else ""


def _baseline_target(ref: SkeletonRef | None, model: str) -> Any:
    """The target Skeleton of a baseline retarget without loading the model: presets scale the
    checkpoint's default skeleton (its sidecar JSON), files and character folders are read."""
    from flowcore.model import api
    from flowcore.model.checkpoint import read_sidecar
    from flowcore.motion.skeleton import Skeleton
    from flowcore.motion.topology import default_skeleton

    if ref is not None and ref.kind in ("bvh", "character"):
        return api.resolve_skeleton(ref.path, default_skeleton())
    base = default_skeleton()
    ckpt = api.DEFAULT_CHECKPOINT if model == "default" else Path(model)
    with contextlib.suppress(FlowreelError, OSError, ValueError, KeyError):
        sc = read_sidecar(ckpt)
        base = Skeleton.from_dict(sc.default_skeleton) if sc.default_skeleton else default_skeleton(
            sc.topology or "flowreel22")
    return base if ref is None or ref.kind == "default" else api.resolve_skeleton(ref.name, base)


def run_job(job: Job, out_root: str | Path, executor: Executor | None = None, **kwargs: Any) -> RunResult:
    """Convenience wrapper: Runner(job, out_root, executor, **kwargs).run()."""
    return Runner(job, out_root, executor, **kwargs).run()
