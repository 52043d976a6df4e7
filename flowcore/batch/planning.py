"""What a run does and under which keys: content hashes, the code versions in every cache key,
a task's motion and render keys, which tasks a run (or a shard of it) takes, and the render
request of a task.

Cache: each task's motion is keyed by sha256(resolved spec, its input's key or file hash, skeleton
file hashes, checkpoint id, model-code version); its renders by sha256(motion key, every render
setting (style, resolved colour, camera, text, poster frame, ...), the label and caption drawn,
render-code version). A task is skipped when `tasks/<id>/task.json` holds the same key and every
file it lists still has the recorded sha256 (flowcore.batch.manifest).

`shard=(i, n)` (1-based) runs a deterministic share of the tasks: whole connected components of the
dependency graph, balanced greedily by size.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Mapping, Sequence

import flowcore
from flowcore.base.errors import InputError
from flowcore.base.sources import code_hash
from flowcore.batch.jobs import Job, PlannedTask, SkeletonRef
from flowcore.batch.layout import Layout
from flowcore.batch.rendering import PAGE_CHECKER_CM, caption, drawn_label

KEY_VERSION = 1
MODEL_KINDS = ("generate", "edit", "retarget", "edit_retarget")


# --------------------------------------------------------------------------------------------------
# Hashing and code versions
# --------------------------------------------------------------------------------------------------

def canonical(obj: Any) -> bytes:
    """The bytes a key hashes: sorted-key compact JSON (non-JSON values through str())."""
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


def tree_hash(root: Path, patterns: Sequence[str], exclude: set[str] = frozenset()) -> str:
    """16 hex digits over the paths and bytes of the files under `root` matching `patterns`."""
    h = hashlib.sha256()
    for pat in patterns:
        for f in sorted(root.glob(pat)):
            if f.name in exclude or not f.is_file():
                continue
            h.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()[:16]


# What shapes a cached result (flowcore.base.sources follows their imports): the model tasks run
# flowcore.model.api through the executor (flowcore.batch.execution: parameters, skeletons, source
# resampling, import tasks' loading and crops, baselines; the motion loader and the floor check);
# render tasks run flowcore.batch.rendering.render_task, i.e. the renderer package and the Motion ->
# Character bridge.
MODEL_CODE = ("flowcore.model.api", "flowcore.motion.motion", "flowcore.motion.grounding",
              "flowcore.batch.execution")
MODEL_DATA = ("flowcore/motion/topologies/*.yaml",)
RENDER_CODE = ("renderer", "renderer.api", "renderer.skinning", "renderer.settings", "renderer.camera",
               "flowcore.batch.character", "flowcore.batch.rendering")


def code_versions() -> dict[str, str]:
    """Versions that enter cache keys: the model code (the import closure of what makes a motion) and
    the render code (the closure of what makes pixels). Pages, the CLI, jobs, training, evaluation and
    test-only modules are outside both closures, so editing them never invalidates motions or videos."""
    return {"flowreel": flowcore.__version__, "model_code": code_hash(MODEL_CODE, MODEL_DATA),
            "render_code": code_hash(RENDER_CODE)}


# --------------------------------------------------------------------------------------------------
# Keys
# --------------------------------------------------------------------------------------------------

def skeleton_key(ref: SkeletonRef | None) -> Any:
    """A skeleton reference with the content of the files it names."""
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


def motion_key(t: PlannedTask, source_key: str | None, checkpoint: str | None, codes: Mapping[str, str]) -> str:
    """The cache key of a task's motion. `source_key`: the motion key of the task it reads (None for a
    file source, which enters by its sha256); `checkpoint`: the checkpoint id (None: no model)."""
    src: Any = None
    if t.source is not None:
        src = {"task": source_key} if t.source.task else {"file_sha256": sha256_file(t.source.file)}
    return sha256_bytes(canonical({
        "v": KEY_VERSION, "kind": t.kind, "params": t.params, "source": src,
        "skeleton": skeleton_key(t.skeleton), "checkpoint": checkpoint,
        "code": codes["model_code"] if t.kind in MODEL_KINDS or t.kind == "import" else None}))


def render_key(t: PlannedTask, mkey: str, spec: Mapping[str, Any], codes: Mapping[str, str]) -> str:
    """Every input of a render: the motion, all render settings (style, colour, camera, text,
    poster frame, ...), the label and caption drawn, the render code and the page floor."""
    mesh = spec.get("mesh")
    if mesh:  # the mesh file's content, not only its path
        spec = {**spec, "mesh_sha256": sha256_file(mesh) if Path(mesh).is_file() else None}
    return sha256_bytes(canonical({"v": KEY_VERSION, "motion": mkey, "render": spec,
                                   "label": drawn_label(t, spec), "caption": caption(t, spec),
                                   "code": codes["render_code"], "floor": [0.0, PAGE_CHECKER_CM]}))


# --------------------------------------------------------------------------------------------------
# Files of a task, render requests
# --------------------------------------------------------------------------------------------------

MOTION_FILES = ("motion.npz", "motion.bvh", "metrics.json")


def motion_files(t: PlannedTask) -> list[str]:
    """The files of a task's motion (tasks/<id>/), cached under its motion key."""
    return list(MOTION_FILES)


def render_files(t: PlannedTask) -> list[str]:
    """The files of a task's renders, cached under its render key (none with `video: false`)."""
    r = t.render
    if not r.get("video", True):
        return []
    names = ["video.mp4"]
    if r.get("poster", True):
        names.append("poster.png")
    if r.get("filmstrip", 0) > 0:
        names.append("filmstrip.png")
    return names


def render_request(t: PlannedTask, layout: Layout, spec: Mapping[str, Any] | None = None) -> dict:
    """The request (flowcore.batch.rendering.render_task) that renders a task's own files."""
    r = dict(t.render if spec is None else spec)
    return {"motion": str(layout.motion_npz(t.id)), "video": str(layout.video(t.id)),
            "poster": str(layout.poster(t.id)) if r.get("poster", True) else None,
            "filmstrip": str(layout.filmstrip(t.id)) if r.get("filmstrip", 0) > 0 else None,
            "filmstrip_frames": r.get("filmstrip", 0), "render": r, "label": drawn_label(t, r),
            "caption": caption(t, r)}


# --------------------------------------------------------------------------------------------------
# Selection and shards
# --------------------------------------------------------------------------------------------------

def expand_ids(job: Job, ids: Sequence[str]) -> list[str]:
    """Task ids, a group id (the id written in the job file) standing for all of its tasks."""
    out = []
    for i in ids:
        out.extend(job.groups.get(i, [i]) if i not in job.tasks else [i])
    return out


def check_ids(job: Job, ids: Sequence[str], what: str) -> None:
    unknown = [i for i in ids if i not in job.tasks and i not in job.groups]
    if unknown:
        raise InputError(f"{what}: unknown task id(s) {', '.join(unknown)}", job.file)


def select_tasks(job: Job, only: Sequence[str] | None = None, shard: tuple[int, int] | None = None,
                 merge: bool = False) -> list[str]:
    """The tasks a run takes, in run order: `only` (and what they depend on), of shard i of n; none
    for a merge (which builds pages and studies from the shards' outputs)."""
    ids = list(job.tasks)
    if only:
        want: set[str] = set()
        stack = expand_ids(job, only)
        while stack:
            t = stack.pop()
            if t not in want:
                want.add(t)
                stack.extend(job.tasks[t].deps)
        ids = [t for t in ids if t in want]
    if shard is not None:
        assign = shard_assignment(job, shard[1])
        ids = [t for t in ids if assign[t] == shard[0]]
    return [] if merge else ids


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
