"""The run's pages: one page per comparison (rows of clips, shared-camera row renders, plots) and
the index page (comparisons, studies, every task with its status, poster and files).

Comparison cells restyled by a comparison's `render:` or shared camera are rendered again under
compare/<id>/, keyed like task renders (motion key, render settings, camera, poster frame); plots
are cached by content under compare/plots/. Files no page refers to any more are removed.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import json
import sys
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import flowcore
from flowcore.batch.character import motion_file_arrays
from flowcore.batch.jobs import Job, PlannedTask, merge_render
from flowcore.batch.layout import Layout
from flowcore.batch.manifest import Floors, TaskRecord
from flowcore.batch.planning import canonical, render_request, sha256_bytes
from flowcore.batch.rendering import RenderPool, hex_rgb, render_settings, render_task

OK = ("done", "cached")


class Pages:
    """Builds a run's pages from its job, output layout and task records.

    render_key(task, motion key, spec): the render key of a task's motion with a render dict
    (flowcore.batch.planning.render_key with the run's code versions); render / pool: the run's
    render function (render_task unless given: a merge has no model executor) and workers
    (comparison-row renders go to the pool when `jobs` > 1)."""

    def __init__(self, job: Job, layout: Layout, records: Mapping[str, TaskRecord], codes: Mapping[str, str],
                 floors: Floors, render_key: Callable[[PlannedTask, str, Mapping[str, Any]], str],
                 render: Callable[[dict], dict] | None = None, pool: RenderPool | None = None, jobs: int = 1):
        self.job, self.layout, self.records, self.codes = job, layout, records, codes
        self.floors, self.render_key, self.pool, self.jobs = floors, render_key, pool, jobs
        self.render = render or render_task

    def _ok(self, tid: str | None) -> bool:
        return bool(tid) and self.records[tid].status in OK

    # ---- cells
    def clip(self, tid: str | None, page_dir: Path, shared: tuple[Path | None, Path | None] | None = None,
             spec: Mapping[str, Any] | None = None):
        from renderer import report

        if tid is None:
            return None
        t = self.job.tasks[tid]
        rec = self.records[tid]
        lay = self.layout
        rel = lambda p: report.relpath(p, page_dir)  # noqa: E731
        has = lambda n: n in rec.files  # noqa: E731
        if rec.status not in OK:
            return report.Clip(label=t.label, kind=t.kind, note=f"{rec.status}: {rec.error or ''}".strip(": "))
        metrics = {}
        with contextlib.suppress(OSError, ValueError):
            metrics = {k: v for k, v in json.loads(lay.metrics(tid).read_text()).items() if k not in ("frames",)}
        params = {k: v for k, v in t.params.items() if k not in ("prompt", "source_prompt") and v is not None}
        if t.skeleton is not None:
            params["skeleton" if t.kind == "generate" else "target"] = t.skeleton.name
        links = {"BVH": rel(lay.motion_bvh(tid)), "npz": rel(lay.motion_npz(tid)), "metrics": rel(lay.metrics(tid))}
        if has("video.mp4"):
            links = {"MP4": rel(lay.video(tid)), **links}
        vfps, vframes = self.video_length(tid, spec)
        floor = self.floors(tid)
        if floor is not None:
            metrics = {**metrics, "floor offset (cm)": floor["offset_cm"]}
        video = lay.video(tid) if has("video.mp4") else None
        poster = lay.poster(tid) if has("poster.png") else None
        if shared is not None:  # the comparison row's render (shared camera, page styling or poster frame)
            video, poster = shared[0] or video, shared[1]
        motion3d = None  # joints for the page's 3D viewer (renderer/report.py writes them beside the page)
        if has("motion.npz"):
            with contextlib.suppress(OSError, ValueError, KeyError):
                a = motion_file_arrays(lay.motion_npz(tid))
                motion3d = report.Motion3D(positions=a["positions"], parents=a["parents"], fps=float(a["fps"]),
                                           joint_names=[str(n) for n in a.get("joint_names", [])] or None,
                                           color=hex_rgb((spec or t.render).get("color")))
        return report.Clip(
            label=t.label, kind=t.kind, fps=vfps, frames=int(vframes),
            video=rel(video) if video else None, poster=rel(poster) if poster else None,
            filmstrip=rel(lay.filmstrip(tid)) if has("filmstrip.png") else None,
            prompt=t.params.get("prompt") or None, source_prompt=t.params.get("source_prompt"),
            params=params, metrics=metrics, links=links,
            warnings=_warnings(floor, t, rec), motion3d=motion3d)

    def video_length(self, tid: str, spec: Mapping[str, Any] | None = None) -> tuple[float, int]:
        """(fps, frames) of a task's video, or of its render with `spec` (a comparison's fps)."""
        t, rec = self.job.tasks[tid], self.records[tid]
        if spec is not None and spec.get("fps") != t.render.get("fps"):
            vfps = float(spec.get("fps") or rec.fps or 30.0)
            return vfps, int(round((rec.frames or 0) * vfps / (rec.fps or vfps)))
        vfps = float(rec.video_fps or t.render.get("fps") or rec.fps or 30.0)
        return vfps, int(rec.video_frames or round((rec.frames or 0) * vfps / (rec.fps or vfps)))

    def cell_spec(self, c, tid: str) -> dict:
        """A comparison cell's render dict: the task's, with the comparison's `render:` keys over it
        (its `colors` entry for the task's method replaces the task's colour)."""
        t = self.job.tasks[tid]
        over = dict(getattr(c, "render", None) or {})
        colors = over.pop("colors", None) or {}
        spec = merge_render(t.render, over)
        if t.method in colors:
            spec["color"] = colors[t.method]
        return spec

    # ---- comparison-row renders
    def row_renders(self, c, r: int, cells: Sequence[str | None], used: set[Path],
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
        (`prerender_rows` makes them in worker processes)."""
        from renderer.api import poster_index
        from renderer.camera import shared_framing

        ok = [(k, tid) for k, tid in enumerate(cells) if self._ok(tid) and "video.mp4" in self.records[tid].files]
        specs = {k: self.cell_spec(c, tid) for k, tid in ok}
        if not ok:
            return {}, specs, 0
        lengths = {k: self.video_length(tid, specs[k])[1] for k, tid in ok}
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
            key = sha256_bytes(canonical([self.render_key(t, rec.motion_key or "", spec), dist, ty, want]))[:16]
            d = self.layout.compare_dir(c.id)
            video = d / f"r{r}-c{k}-{key}.mp4" if restyled else None
            poster = d / f"r{r}-c{k}-{key}.png" if spec.get("poster", True) else None
            if not ((video is None or video.is_file()) and (poster is None or poster.is_file())):
                req = {**render_request(t, self.layout, spec), "video": str(video) if video else None,
                       "poster": str(poster) if poster else None, "poster_frame": want,
                       "filmstrip": None, "filmstrip_frames": 0, "camera_distance": dist, "camera_target_y": ty}
                if pending is not None:
                    pending.append(req)
                    continue
                try:
                    self.render(req)
                except Exception as exc:  # noqa: BLE001 - the cell falls back to the task's own video
                    print(f"flowreel run: comparison {c.id} row {r + 1}: render of {tid} for the page failed "
                          f"({exc}); showing its own video", file=sys.stderr)
                    continue
            used.update(p for p in (video, poster) if p is not None)
            out[k] = (video, poster)
        return out, specs, start

    def render_slice_rows(self, tasks: set[str]) -> None:
        """Make the missing renders of every comparison row whose cells are all in `tasks` (a cluster
        member's or a shard's slice, just made), on the workers or inline, so that the merge finds
        them cached instead of rendering every row alone. A comparison's usual row, one source with
        the methods made from it, is one source-linked group and so always in one slice. One that
        fails is left to the merge, which tries it again and reports it on the page."""
        reqs: list[dict] = []
        for c in self.job.comparisons:
            for r, (_, cells) in enumerate(c.rows):
                if any(cells) and all(tid is None or tid in tasks for tid in cells):
                    self.row_renders(c, r, cells, set(), pending=reqs)
        if self.jobs > 1 and self.pool is not None:
            cf.wait([self.pool.submit(self.render, q) for q in reqs])
            return
        for q in reqs:
            with contextlib.suppress(Exception):
                self.render(q)

    def prerender_rows(self) -> list[cf.Future]:
        """With render workers (`jobs` > 1), start every comparison row's missing renders on them
        (futures). A render that fails there is retried inline by `row_renders`, which reports it."""
        if self.jobs <= 1 or self.pool is None:
            return []
        reqs: list[dict] = []
        for c in self.job.comparisons:
            for r, (_, cells) in enumerate(c.rows):
                self.row_renders(c, r, cells, set(), pending=reqs)
        return [self.pool.submit(self.render, q) for q in reqs]

    # ---- comparison-row plots
    def row_plots(self, c, r: int, cells: Sequence[str | None], page_dir: Path) -> list:
        """The row's plots (`c.plots`: foot contacts, root trajectory, joint speed of its cells), made
        unless their PNGs, named by content, are there: [renderer.report.Plot]."""
        from renderer import report

        lay = self.layout
        ok = [tid for tid in cells if self._ok(tid)]
        if not (c.plots and ok):
            return []
        key = sha256_bytes(canonical([c.plots, [(tid, self.records[tid].motion_key, self.job.tasks[tid].label)
                                                for tid in ok]]))[:12]
        name = f"{c.id}-r{r}-{key}"
        existing = {k: lay.plots / f"{name}-{k}.png" for k in c.plots}
        if all(p.is_file() for p in existing.values()):
            titles = {"contacts": "Foot contacts", "trajectory": "Root trajectory", "speed": "Joint speed"}
            return [report.Plot(titles[k], report.relpath(p, page_dir), titles[k]) for k, p in existing.items()]
        arrays = []
        for tid in ok:
            a = motion_file_arrays(lay.motion_npz(tid))
            arrays.append((self.job.tasks[tid].label, a["positions"], a.get("contacts"), float(a["fps"])))
        return report.row_plots(lay.plots, page_dir, name, arrays, c.plots)

    def prerender_plots(self) -> None:
        """Every comparison row's plots, made here while the render workers draw the row videos
        (prerender_rows); build() then finds them."""
        for c in self.job.comparisons:
            for r, (_, cells) in enumerate(c.rows):
                self.row_plots(c, r, cells, self.layout.compare_page(c.id).parent)

    # ---- pages
    def build(self) -> Path:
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
                row, specs, start = self.row_renders(c, r, cells, used_rows)
                clips = [self.clip(tid, page_path.parent, row.get(k), specs.get(k)) for k, tid in enumerate(cells)]
                plots = self.row_plots(c, r, cells, page_path.parent)
                used_plots |= {Path(p.src).name for p in plots}
                rows.append(report.Row(label=label, clips=clips, plots=plots, start=start))
            page = report.ComparisonPage(title=c.title, columns=c.columns, rows=rows, description=c.description,
                                         job_title=self.job.title, index_href="../index.html",
                                         shared_camera=getattr(c, "camera", "shared") == "shared")
            report.write_comparison_page(page_path, page, assets="../assets")
            n_missing = sum(1 for _, cells in c.rows for tid in cells if tid and not self._ok(tid))
            links.append(report.IndexLink(c.title, report.relpath(page_path, lay.root),
                                          f"{len(c.rows)} row(s)" + (f", {n_missing} missing" if n_missing else "")))
        if lay.plots.is_dir():  # drop plots no page refers to any more
            for p in lay.plots.glob("*.png"):
                if p.name not in used_plots:
                    p.unlink()
        for c in self.job.comparisons:  # ... and shared-camera row renders
            d = lay.compare_dir(c.id)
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
        rel = lambda p: report.relpath(p, lay.root)  # noqa: E731
        for tid, t in self.job.tasks.items():
            rec = self.records[tid]
            tl = {}
            if "video.mp4" in rec.files:
                tl["MP4"] = rel(lay.video(tid))
            if "motion.bvh" in rec.files:
                tl.update({"BVH": rel(lay.motion_bvh(tid)), "npz": rel(lay.motion_npz(tid)),
                           "metrics": rel(lay.metrics(tid))})
            status = rec.status + (f": {rec.error}" if rec.error else "")
            secs = None if rec.model_s is None and rec.render_s is None else (rec.model_s or 0) + (rec.render_s or 0)
            floor = self.floors(tid)
            tasks.append(report.IndexTask(id=tid, kind=t.kind, label=t.label, method=t.method,
                                          prompt=t.params.get("prompt") or None, status=status,
                                          poster=rel(lay.poster(tid)) if "poster.png" in rec.files else None,
                                          links=tl, seconds=secs,
                                          backend=rec.backend if "video.mp4" in rec.files else None,
                                          warnings=_warnings(floor, t, rec)))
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


def _warnings(floor: Mapping[str, Any] | None, t: Any, rec: Any) -> list[str]:
    """A task's warnings on pages: its floor check's, and its prompt's when far from the model's
    vocabulary (issue 25; flowcore.model.vocabulary)."""
    out = [floor["warning"]] if floor and floor.get("warning") else []
    check = getattr(rec, "prompt_check", None)
    if check and not check.get("known", True):
        from flowcore.model.vocabulary import PromptCheck

        with contextlib.suppress(KeyError, TypeError, ValueError):
            out.append(PromptCheck.from_json(str(t.params.get("prompt") or ""), check).message())
    return out

