"""A job's supplementary videos (`videos:`): their sections built from what the run made (task
videos, a comparison's shared-camera row renders with its labels and colours, sweep strips, one
motion on several characters), encoded and joined by renderer.video_compose_build, recorded in
run.json and shown on the index page.

Why the job file is read again here: the reference checks need the expanded plan (sweep members,
comparisons), and the `videos:` key's lines; both are in the job file and its Job, so this module
plans videos from them without the job plan holding them (flowreel validate and flowreel video both
call `plan_job_videos`).

Anonymous videos: every string a video draws or writes (titles, captions, labels, the task videos'
burned-in labels and prompts) is checked for the user's name, the host's name, paths and file
names before anything is encoded; the container keeps no title, comment or muxer strings.
"""

from __future__ import annotations

import difflib
import getpass
import json
import os
import re
import socket
import sys
from pathlib import Path
from typing import Any, Mapping, Sequence

from pydantic import TypeAdapter, ValidationError

from flowcore.base.errors import FlowreelError, JobError
from flowcore.batch.jobfile.marks import MAX_JOB_BYTES, job_error, load_yaml, read_limited
from flowcore.batch.jobfile.pydantic_errors import pydantic_error
from flowcore.batch.jobs import Job
from flowcore.batch.layout import Layout
from flowcore.batch.manifest import TaskRecord, write_json_atomic
from flowcore.batch.rendering import hex_rgb
from flowcore.batch.video_schema import PlannedSection, PlannedVideo, VideoSpec, plan_videos

OK = ("done", "cached")
DEFAULT_MEDIA_SECONDS = 2.0  # a media section none of whose clips exists


# --------------------------------------------------------------------------------------------------
# Planning (validation with file:line)
# --------------------------------------------------------------------------------------------------

def plan_job_videos(job: Job, text: str | None = None) -> list[PlannedVideo]:
    """The job's `videos:` resolved against its plan. Raises JobError naming file:line:col."""
    if text is None:
        if not Path(job.file).is_file():  # a job parsed from text (tests): no videos to plan
            return []
        text = read_limited(Path(job.file), MAX_JOB_BYTES, "job file", JobError).decode("utf-8", "replace")
    data, smap = load_yaml(text, job.file)
    raw = data.get("videos") if isinstance(data, dict) else None
    if raw is None:
        return []
    try:
        specs = TypeAdapter(list[VideoSpec]).validate_python(raw)
    except ValidationError as exc:
        raise pydantic_error(smap, Path(job.file), data, exc, prefix=("videos",)) from None

    def err(message: str, path: tuple = (), key: bool = False) -> JobError:
        return job_error(message, job.file, smap.key(path) if key else smap.value(path))

    def line(path: tuple) -> int | None:
        m = smap.value(path)
        return m.line if m else None

    def ref(value: str, path: tuple) -> list[str]:
        if value in job.tasks:
            return [value]
        if value in job.groups:
            return list(job.groups[value])
        hint = difflib.get_close_matches(value, list(job.groups) + list(job.tasks), n=1)
        raise err(f"unknown task id {value!r}" + (f" (did you mean '{hint[0]}'?)" if hint else "")
                  + "; expected the id of a task in this job (or of one of its sweep members)", path)

    videos = plan_videos(specs, err, line, job.tasks, job.groups, job.comparisons, ref, job.title)
    for i, v in enumerate(videos):
        if v.anonymous:
            check_anonymous(v, i, job, err)
    return videos


# --------------------------------------------------------------------------------------------------
# Anonymity
# --------------------------------------------------------------------------------------------------

_PATH_RE = re.compile(r"(?:^|[\s(\"'])(?:/|~/|\.\.?/|[A-Za-z]:\\)[^\s]*")
_FILE_RE = re.compile(r"\b[\w.-]+\.(?:bvh|npz|gz|ya?ml|json|mp4|webm|png|jpe?g|pt|ckpt|pth|py|obj|glb|gltf|fbx)\b",
                      re.IGNORECASE)


#: Account and host names that name nobody (and are words of captions: "root trajectory").
GENERIC_NAMES = {"root", "user", "admin", "ubuntu", "debian", "runner", "localhost", "nobody"}


def identifying_names() -> list[tuple[str, str]]:
    """(name, what) pairs an anonymous video must not show: the user's and the machine's names."""
    out: list[tuple[str, str]] = []
    users = {os.environ.get(k, "") for k in ("USER", "LOGNAME", "USERNAME")}
    try:
        users.add(getpass.getuser())
    except Exception:  # noqa: BLE001 - no passwd entry
        pass
    home = Path.home().name
    users.add(home)
    for u in sorted(users):
        if len(u) >= 2 and u.lower() not in GENERIC_NAMES:
            out.append((u, "the user name"))
    host = socket.gethostname()
    for h in sorted({host, host.split(".")[0]}):
        if len(h) >= 2 and h.lower() not in GENERIC_NAMES:
            out.append((h, "the host name"))
    return out


def identifying(text: str, names: Sequence[tuple[str, str]] | None = None) -> str | None:
    """What in `text` names a person, machine, path or file (None: nothing)."""
    for name, what in names if names is not None else identifying_names():
        if re.search(rf"(?<![A-Za-z0-9]){re.escape(name)}(?![A-Za-z0-9])", text, re.IGNORECASE):
            return f"{what} {name!r}"
    m = _PATH_RE.search(text)
    if m:
        return f"a path ({m.group(0).strip()!r})"
    m = _FILE_RE.search(text)
    if m:
        return f"a file name ({m.group(0)!r})"
    return None


def section_strings(s: PlannedSection, job: Job) -> list[tuple[str, str]]:
    """(what, text) of everything a section shows: its own text and, for clips, the labels and
    prompts the task videos have burned in."""
    out = [("title", s.title), ("text", s.text), ("subtitle", s.subtitle), ("caption", s.caption)]
    out += [("row label", r) for r in s.row_labels]
    for c in s.cells:
        out.append(("cell label", c.label))
        if c.task:
            t = job.tasks[c.task]
            out += [(f"task {c.task}'s label", t.label), (f"task {c.task}'s prompt", t.params.get("prompt") or "")]
    return [(w, x) for w, x in out if x]


_OWN_KEYS = ("title", "text", "subtitle", "caption")


def check_anonymous(v: PlannedVideo, index: int, job: Job, err) -> None:
    """Refuse (JobError at the section's line) an anonymous video that would show a name or path."""
    names = identifying_names()
    for j, s in enumerate(v.sections):
        for what, text in section_strings(s, job):
            found = identifying(text, names)
            if found:
                raise err(f"video '{v.id}' is anonymous, but section {j + 1} ({s.kind}) shows {found} in its {what}; "
                          "anonymous videos carry no user, host, path or file names",
                          ("videos", index, "sections", j) + ((what,) if what in _OWN_KEYS else ()))


# --------------------------------------------------------------------------------------------------
# Sections from the run's outputs
# --------------------------------------------------------------------------------------------------

class SectionBuilder:
    """Turns planned sections into renderer SectionJobs with the run's files."""

    def __init__(self, job: Job, layout: Layout, records: Mapping[str, TaskRecord], pages: Any):
        self.job, self.layout, self.records, self.pages = job, layout, records, pages
        self._rows: dict[tuple[str, int], dict] = {}

    def _ok_video(self, tid: str | None) -> bool:
        return bool(tid) and self.records[tid].status in OK and "video.mp4" in self.records[tid].files

    def _note(self, tid: str) -> str:
        rec = self.records[tid]
        if rec.status not in OK:
            return f"{tid}: {rec.status}"
        return f"{tid}: no video (render.video is off)"

    def _row_video(self, cid: str, tid: str) -> Path | None:
        """The comparison's shared-camera render of a cell (the page's), or None (the task's own)."""
        if self.pages is None:
            return None
        c = next(c for c in self.job.comparisons if c.id == cid)
        for r, (_, cells) in enumerate(c.rows):
            if tid in cells:
                key = (cid, r)
                if key not in self._rows:
                    try:
                        self._rows[key] = self.pages.row_renders(c, r, cells, set())[0]
                    except Exception as exc:  # noqa: BLE001 - the cell shows the task's own video
                        print(f"flowreel video: comparison {cid} row {r + 1}: {exc}", file=sys.stderr)
                        self._rows[key] = {}
                video = self._rows[key].get(cells.index(tid), (None, None))[0]
                return Path(video) if video is not None and Path(video).is_file() else None
        return None

    def _color(self, s: PlannedSection, tid: str):
        spec = self.job.tasks[tid].render
        if s.kind == "comparison" and self.pages is not None:
            c = next(c for c in self.job.comparisons if c.id == s.comparison)
            spec = self.pages.cell_spec(c, tid)
        return hex_rgb(spec.get("color"))

    def build(self, v: PlannedVideo, s: PlannedSection):
        from renderer.video_compose import Cell, Section, best_wrap
        from renderer.video_compose_build import ClipRef, SectionJob, file_sha256

        W, H, fps = v.width, v.height, v.fps
        if s.kind in ("title", "text"):
            n = max(1, round((s.seconds or 1.0) * fps))
            sec = Section(kind=s.kind, width=W, height=H, fps=fps, n_frames=n, text=s.text, subtitle=s.subtitle,
                          caption=s.caption, transition=v.transition)
            return SectionJob(sec, [], s.title, s.caption)
        cells, clips, aspect = [], [], None
        for pc in s.cells:
            if pc.task is None:
                cells.append(None)
                clips.append(None)
                continue
            t = self.job.tasks[pc.task]
            if not self._ok_video(pc.task):
                cells.append(Cell(label=pc.label, color=self._color(s, pc.task), note=self._note(pc.task)))
                clips.append(None)
                continue
            rec = self.records[pc.task]
            path = (self._row_video(s.comparison, pc.task) if s.kind == "comparison" else None) or self.layout.video(pc.task)
            clips.append(ClipRef(str(path), file_sha256(path), int(rec.video_frames or rec.frames or 1),
                                 float(rec.video_fps or t.render.get("fps") or rec.fps or 30.0)))
            cells.append(Cell(label=pc.label, color=self._color(s, pc.task)))
            if aspect is None:
                aspect = float(t.render.get("width") or 1) / float(t.render.get("height") or 1)
        if s.seconds:
            n = max(1, round(s.seconds * fps))
        else:
            lengths = [round(c.n_frames * fps / c.fps) for c in clips if c is not None]
            n = max(1, int(-(-max(lengths) * s.repeat // s.speed))) if lengths else round(DEFAULT_MEDIA_SECONDS * fps)
        rows, cols = s.rows, s.cols
        if s.kind in ("sweep", "gallery") and rows == 1 and cols > 1:
            # a strip wraps into the rows that give the largest cells (a comparison keeps its rows)
            rows, cols = best_wrap(cols, W, H, aspect or 1.0, bool(s.title), bool(s.caption))
            cells = cells + [None] * (rows * cols - len(cells))
            clips = clips + [None] * (rows * cols - len(clips))
        sec = Section(kind="grid", width=W, height=H, fps=fps, n_frames=n, heading=s.title, caption=s.caption,
                      rows=rows, cols=cols, aspect=aspect or 1.0, cells=cells, row_labels=list(s.row_labels),
                      speed=s.speed, transition=v.transition)
        return SectionJob(sec, clips, s.title, s.caption)


# --------------------------------------------------------------------------------------------------
# Building
# --------------------------------------------------------------------------------------------------

def videos_dir(layout: Layout) -> Path:
    return layout.root / "videos"


def build_job_videos(job: Job, layout: Layout, records: Mapping[str, TaskRecord], codes: Mapping[str, str],
                     pages: Any = None, only: Sequence[str] | None = None, quiet: bool = False) -> dict[str, dict]:
    """Build the job's videos (all, or those in `only`); record them in videos/<id>.json and in
    run.json's "videos", and show them on the index page. A video that fails to build is recorded
    with its error; the others are still built."""
    from renderer.video_compose_build import VideoJob, build_video, prune_sections, sections_in

    planned = plan_job_videos(job)
    if only:
        known = {v.id for v in planned}
        for vid in only:
            if vid not in known:
                hint = difflib.get_close_matches(vid, list(known), n=1)
                raise FlowreelError(f"--only: no video {vid!r} in {job.file}" + (f" (did you mean '{hint[0]}'?)" if hint
                                    else f"; its videos: {', '.join(sorted(known)) or 'none'}"))
    if not planned:
        return {}
    out = videos_dir(layout)
    sections_dir = out / "sections"
    builder = SectionBuilder(job, layout, records, pages)
    results: dict[str, dict] = {}
    for v in planned:
        meta = out / f"{v.id}.json"
        old = _read_json(meta)
        if only and v.id not in only:
            if old:
                results[v.id] = old
            continue
        try:
            vj = VideoJob(id=v.id, width=v.width, height=v.height, fps=v.fps, max_mb=v.max_mb, anonymous=v.anonymous,
                          title=None if v.anonymous else v.title, sections=[builder.build(v, s) for s in v.sections])
            rec = build_video(vj, out, sections_dir, codes.get("flowreel", ""), old)  # clips enter by sha256
            rec["status"] = "done"
            if not rec["within_budget"]:
                print(f"flowreel video: {v.id}: {rec['mb']:.2f} MB is over max_mb {v.max_mb:g}", file=sys.stderr)
        except (FlowreelError, OSError, ValueError) as exc:
            rec = {"id": v.id, "status": "failed", "error": str(exc)}
            print(f"flowreel video: {v.id} failed ({exc})", file=sys.stderr)
        write_json_atomic(meta, rec)
        results[v.id] = rec
        if not quiet and rec.get("status") == "done":
            print(f"flowreel video: {out / rec['file']}: {rec['seconds']:.1f} s, {rec['mb']:.2f} MB "
                  f"(max {v.max_mb:g}), {rec['kbps']:.0f} kbit/s; {rec['encoded']} section(s) encoded, "
                  f"{rec['reused']} reused", file=sys.stderr)
    prune_sections(sections_dir, sections_in(list(results.values())))
    _record_in_run_json(layout, results)
    _show_on_index(layout, planned, results)
    return results


def _read_json(path: Path) -> dict | None:
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
        return d if isinstance(d, dict) else None
    except (OSError, ValueError):
        return None


def _record_in_run_json(layout: Layout, results: Mapping[str, dict]) -> None:
    man = _read_json(layout.run_json)
    if man is None:
        return
    man["videos"] = {k: {x: y for x, y in r.items() if x not in ("pass1_keys",)} for k, r in results.items()}
    write_json_atomic(layout.run_json, man)


def _show_on_index(layout: Layout, planned: Sequence[PlannedVideo], results: Mapping[str, dict]) -> None:
    from renderer.video_compose_page import IndexVideo, show_videos

    if not layout.index.is_file():
        return
    items = []
    for v in planned:
        r = results.get(v.id)
        if not r or r.get("status") != "done":
            continue
        items.append(IndexVideo(id=v.id, title=v.id if v.anonymous else v.title, src=f"videos/{r['file']}",
                                poster=f"videos/{r['poster']}", vtt=f"videos/{r['vtt']}",
                                chapters_vtt=f"videos/{r['chapters_vtt']}", contact_sheet=f"videos/{r['contact_sheet']}",
                                chapters=[(s["title"], s["start"]) for s in r["sections"]],
                                note=f"{r['seconds']:.1f} s, {r['mb']:.2f} MB of {v.max_mb:g} MB, "
                                     f"{r['size'][0]}x{r['size'][1]}" + (", anonymous" if v.anonymous else "")))
    show_videos(layout.index, items)
