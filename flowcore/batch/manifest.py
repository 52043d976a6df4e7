"""What a run records: per task a `TaskRecord` and its `tasks/<id>/task.json` (status, keys, files
with their sha256, timings), the motion metrics (`metrics.json`) and floor checks shown on pages,
and the run's manifest `run.json` (or `shards/run-<i>-of-<n>.json`).

A task's outputs are trusted only while its task.json lists them with the sha256 they still have:
every write is temp + rename (flowcore.base.atomic) and task.json is written last, so a file from an
interrupted run is never trusted.
"""

from __future__ import annotations

import contextlib
import json
import platform
import sys
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from flowcore.base.atomic import atomic_write_json
from flowcore.batch.character import motion_file_arrays
from flowcore.batch.jobs import Job, PlannedTask
from flowcore.batch.layout import Layout
from flowcore.batch.planning import canonical, motion_files, render_files, sha256_file


def write_json_atomic(path: str | Path, obj: Any) -> None:
    """The runner's JSON files (task.json, run.json, metrics.json, build stamps): json.dumps' own
    escaping and NaN rules, one-space indent, written atomically."""
    atomic_write_json(path, obj, indent=1, ensure_ascii=True, allow_nan=True)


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
    # the prompt's check against the model's vocabulary (flowcore.model.vocabulary.PromptCheck.to_json)
    prompt_check: dict | None = None
    backend: str | None = None  # the renderer that drew the video (renderer.backend: gl / raster)
    fit_error_mm: dict | None = None  # a position-only source's IK fit error (mean_mm, max_mm), issue 22


@dataclass
class RunResult:
    out_dir: Path
    index: Path | None
    records: dict[str, TaskRecord]
    manifest: Path

    @property
    def ok(self) -> bool:
        return all(r.status in ("done", "cached", "skipped") for r in self.records.values())


# --------------------------------------------------------------------------------------------------
# Metrics and floor checks (plain numpy on positions/contacts: cheap, shown on pages)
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


class Floors:
    """The floor check of each finished task's motion (flowcore.motion.grounding), computed once per run."""

    def __init__(self, layout: Layout, records: Mapping[str, TaskRecord]):
        self.layout, self.records = layout, records
        self._done: dict[str, dict | None] = {}

    def __call__(self, tid: str) -> dict | None:
        if tid not in self._done:
            self._done[tid] = None
            if self.records[tid].status in ("done", "cached") and "motion.npz" in self.records[tid].files:
                from flowcore.motion.grounding import floor_check

                with contextlib.suppress(OSError, ValueError, KeyError):
                    a = motion_file_arrays(self.layout.motion_npz(tid))
                    self._done[tid] = floor_check(a["positions"], a.get("contacts"), a.get("contact_joints"))
        return self._done[tid]


# --------------------------------------------------------------------------------------------------
# task.json
# --------------------------------------------------------------------------------------------------

def read_task_json(layout: Layout, tid: str) -> dict | None:
    try:
        return json.loads(layout.task_json(tid).read_text())
    except (OSError, ValueError):
        return None


def verified(layout: Layout, tid: str, files: Mapping[str, str]) -> bool:
    """Whether every file of `files` (name -> sha256) is in the task's folder with that sha256."""
    d = layout.task_dir(tid)
    for name, sha in files.items():
        f = d / name
        try:
            if not f.is_file() or sha256_file(f) != sha:
                return False
        except OSError:
            return False
    return True


def has_files(layout: Layout, tid: str, old: Mapping[str, Any] | None, names: Sequence[str]) -> bool:
    """Whether a stored task.json lists `names` and they are intact."""
    return (old is not None and all(n in old.get("files", {}) for n in names)
            and verified(layout, tid, {n: old["files"][n] for n in names}))


def write_task_json(layout: Layout, t: PlannedTask, rec: TaskRecord, codes: Mapping[str, str],
                    checkpoint: str | None) -> None:
    write_json_atomic(layout.task_json(t.id), {
        "format": "flowreel-task", "version": 1, "id": t.id, "kind": t.kind, "group": t.group,
        "label": t.label, "method": t.method, "spec": t.spec(), "status": rec.status,
        "motion_key": rec.motion_key, "render_key": rec.render_key, "files": rec.files,
        "frames": rec.frames, "fps": rec.fps, "video_frames": rec.video_frames, "video_fps": rec.video_fps,
        "model_s": rec.model_s, "render_s": rec.render_s, "prompt_check": rec.prompt_check,
        "fit_error_mm": rec.fit_error_mm, "backend": rec.backend, "code": dict(codes), "checkpoint": checkpoint,
        "written": datetime.now(timezone.utc).isoformat(timespec="seconds")})


def load_unselected(job: Job, layout: Layout, records: Mapping[str, TaskRecord]) -> None:
    """Records of tasks this run did not touch (other shards, --only, --merge) from task.json."""
    for tid, rec in records.items():
        if rec.status != "pending":
            continue
        old = read_task_json(layout, tid)
        t = job.tasks[tid]
        if old is None:
            rec.status = "missing"
            continue
        if canonical(old.get("spec")) != canonical(t.spec()):
            rec.status, rec.error = "missing", "outputs are from an older version of this task"
            continue
        if has_files(layout, tid, old, motion_files(t) + render_files(t)):
            rec.status = "cached"
            rec.files = dict(old["files"])
            rec.motion_key, rec.render_key = old.get("motion_key"), old.get("render_key")
            rec.frames, rec.fps = old.get("frames"), old.get("fps")
            rec.model_s, rec.render_s = old.get("model_s"), old.get("render_s")
            rec.video_frames, rec.video_fps = old.get("video_frames"), old.get("video_fps")
            rec.backend = old.get("backend")
            rec.prompt_check, rec.fit_error_mm = old.get("prompt_check"), old.get("fit_error_mm")
        else:
            rec.status = "missing"


# --------------------------------------------------------------------------------------------------
# run.json
# --------------------------------------------------------------------------------------------------

def write_manifest(job: Job, layout: Layout, records: Mapping[str, TaskRecord], codes: Mapping[str, str],
                   checkpoints: Mapping[str, str], floors: Floors, started: datetime, seconds: float,
                   shard: tuple[int, int] | None, merge: bool) -> Path:
    """run.json (a shard's: shards/run-<i>-of-<n>.json): the job, code and library versions,
    checkpoints, and every task's status, keys, files, timings and floor check."""
    versions = {"python": platform.python_version(), "platform": platform.platform(), "numpy": np.__version__}
    for mod in ("torch", "scipy", "pydantic", "jinja2", "matplotlib", "imageio_ffmpeg"):
        m = sys.modules.get(mod)
        if m is not None:
            versions[mod] = getattr(m, "__version__", "?")
    man = {
        "format": "flowreel-run", "version": 1, "job": job.name, "job_file": str(job.file),
        "job_sha256": sha256_file(job.file) if Path(job.file).is_file() else None,
        "started": started.isoformat(timespec="seconds"),
        "finished": datetime.now(timezone.utc).isoformat(timespec="seconds"), "seconds": seconds,
        "shard": list(shard) if shard else None, "merge": merge, "code": codes,
        "versions": versions, "checkpoints": checkpoints,
        "tasks": {tid: {"status": r.status, "error": r.error, "seed": job.tasks[tid].params.get("seed"),
                        "motion_key": r.motion_key, "render_key": r.render_key, "files": r.files,
                        "model_s": r.model_s, "render_s": r.render_s, "floor": floors(tid),
                        **({"prompt_check": r.prompt_check} if r.prompt_check is not None else {}),
                        **({"fit_error_mm": r.fit_error_mm} if r.fit_error_mm is not None else {}),
                        **({"backend": r.backend} if r.backend is not None else {})}
                  for tid, r in records.items() if r.status != "pending"},
        "resolved_job": job.to_dict(),
    }
    path = layout.shard_json(*shard) if shard else layout.run_json
    write_json_atomic(path, man)
    return path
