"""The `videos:` list of a job file: its schema (pydantic) and its resolution into planned videos
(section kinds checked, task / comparison references resolved, the size budget checked), with
errors that name the file, line and what is wrong like every other job key.

A video is a list of sections: `title` and `text` cards, a `comparison` (the synced grid of one of
the job's comparisons), a `sweep` (the tasks a sweep or `samples` made, as a strip labelled with the
swept parameter), a `gallery` (one motion and its retargets: one motion on several characters) and
a `clip` (one task). Times are seconds; sizes pixels; `max_mb` megabytes (10^6 bytes).

This module imports nothing of the job schema (flowcore.batch.jobfile imports it), so the job
resolver passes in what it knows: the tasks, the groups of expanded ids, the comparisons, and an
`err(message, path)` that turns a data path into a `file:line:col:` error.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Annotated, Any, Callable, Literal, Mapping, Sequence

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, StrictBool, StrictFloat, StrictInt, StrictStr

SECTION_KINDS = ("title", "text", "comparison", "sweep", "gallery", "clip")
TASK_SECTIONS = ("comparison", "sweep", "gallery", "clip")
DEFAULT_SIZE = (1920, 1080)
DEFAULT_FPS = 30.0
DEFAULT_MAX_MB = 100.0
DEFAULT_SECONDS = {"title": 3.0, "text": 2.0}
MAX_SECTIONS = 200
MAX_SECTION_SECONDS = 600.0
#: The lowest rate a video is still readable at, in bits per pixel per frame (x264, line-art renders
#: on flat backgrounds: ~0.01 keeps labels legible). `max_mb` / this rate bounds a video's length.
MIN_BITS_PER_PIXEL = 0.01
#: What the container and the two-pass margin take from `max_mb` (the rate aims at 97 % of it).
BUDGET_FILL = 0.97
_ID_RE = re.compile(r"^[a-z0-9][a-z0-9_-]{0,63}$")

Number = StrictInt | StrictFloat


def _slug(v: str) -> str:
    if not _ID_RE.match(v):
        raise ValueError(f"expected a slug: lowercase letters, digits, '-' and '_', at most 64 characters (got {v!r})")
    return v


def _size(v: list[int]) -> list[int]:
    w, h = v
    for name, x in (("width", w), ("height", h)):
        if not 64 <= x <= 3840:
            raise ValueError(f"{name} {x} is outside 64..3840 pixels")
        if x % 2:
            raise ValueError(f"{name} {x} is odd; H.264 with yuv420p needs even sizes (e.g. [1920, 1080])")
    return v


class _V(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class SectionSpec(_V):
    """One section as written; which keys a kind takes is checked by `plan_videos` (one flat model,
    so that a wrong key gets a message about the section's kind, not about a union)."""

    kind: Literal["title", "text", "comparison", "sweep", "gallery", "clip"]
    title: StrictStr | None = None        # chapter title (defaults per kind)
    text: StrictStr | None = None         # title / text cards
    subtitle: StrictStr | None = None     # title cards
    caption: StrictStr | None = None      # burned in at the bottom, and in the WebVTT file
    seconds: Annotated[Number, Field(gt=0, le=MAX_SECTION_SECONDS)] | None = None
    comparison: StrictStr | None = None
    rows: Annotated[list[Annotated[StrictInt, Field(ge=1)]], Field(min_length=1)] | None = None  # 1-based
    task: StrictStr | None = None
    targets: Annotated[list[StrictStr], Field(min_length=1, max_length=32)] | None = None
    source: StrictBool = False            # sweep: show the swept tasks' source first
    repeat: Annotated[StrictInt, Field(ge=1, le=20)] = 1
    speed: Annotated[Number, Field(ge=0.1, le=4.0)] = 1.0


class VideoSpec(_V):
    id: Annotated[StrictStr, AfterValidator(_slug)]
    title: StrictStr | None = None        # container title (not in anonymous mode); default: the job title
    size: Annotated[list[StrictInt], Field(min_length=2, max_length=2), AfterValidator(_size)] = list(DEFAULT_SIZE)
    fps: Annotated[Number, Field(ge=1, le=120)] = DEFAULT_FPS
    max_mb: Annotated[Number, Field(gt=0, le=4000)] = DEFAULT_MAX_MB
    anonymous: StrictBool = False
    transition: Literal["cut", "fade"] = "cut"
    sections: Annotated[list[SectionSpec], Field(min_length=1, max_length=MAX_SECTIONS)]


#: keys each kind takes besides kind / title / caption
_KIND_KEYS: dict[str, tuple[set[str], set[str]]] = {  # kind -> (required, optional)
    "title": ({"text"}, {"subtitle", "seconds"}),
    "text": ({"text"}, {"seconds"}),
    "comparison": ({"comparison"}, {"rows", "seconds", "repeat", "speed"}),
    "sweep": ({"task"}, {"source", "seconds", "repeat", "speed"}),
    "gallery": ({"task", "targets"}, {"seconds", "repeat", "speed"}),
    "clip": ({"task"}, {"seconds", "repeat", "speed"}),
}


@dataclass
class PlannedCell:
    task: str | None       # task id (None: an empty grid cell)
    label: str


@dataclass
class PlannedSection:
    """A section with its references resolved. `cells` row-major in `rows` x `cols`;
    `seconds`: fixed length (cards, or a media section's `seconds:`), else None = the clips' length
    x repeat / speed. `line`: where it is written (for errors found when building)."""

    kind: str
    title: str
    caption: str
    text: str = ""
    subtitle: str = ""
    seconds: float | None = None
    rows: int = 1
    cols: int = 1
    cells: list[PlannedCell] = field(default_factory=list)
    row_labels: list[str] = field(default_factory=list)
    comparison: str | None = None
    repeat: int = 1
    speed: float = 1.0
    line: int | None = None

    def to_dict(self) -> dict:
        d = {k: v for k, v in vars(self).items() if k != "cells"}
        d["cells"] = [vars(c) for c in self.cells]
        return d


@dataclass
class PlannedVideo:
    id: str
    title: str
    width: int
    height: int
    fps: float
    max_mb: float
    anonymous: bool
    transition: str
    sections: list[PlannedSection]
    line: int | None = None
    max_mb_line: int | None = None

    def to_dict(self) -> dict:
        return {"id": self.id, "title": self.title, "size": [self.width, self.height], "fps": self.fps,
                "max_mb": self.max_mb, "anonymous": self.anonymous, "transition": self.transition,
                "sections": [s.to_dict() for s in self.sections], "line": self.line}

    def min_kbps(self) -> float:
        return MIN_BITS_PER_PIXEL * self.width * self.height * self.fps / 1000.0

    def max_seconds(self) -> float:
        """The longest this video may be at the lowest readable rate within `max_mb`."""
        return self.max_mb * 8e6 * BUDGET_FILL / (self.min_kbps() * 1000.0)


Err = Callable[..., Exception]  # err(message, path, key=False) -> a JobError naming file:line:col


def task_seconds(tasks: Mapping[str, Any], tid: str) -> float | None:
    """A task's length in seconds when the plan knows it (generate's seconds or frames, a crop's
    seconds; an edit or retarget keeps its source's length), else None (known after the run)."""
    seen = 0
    while tid in tasks and seen < 64:
        t = tasks[tid]
        p = t.params
        if p.get("seconds"):
            return float(p["seconds"])
        if p.get("frames") and p.get("fps"):
            return float(p["frames"]) / float(p["fps"])
        if t.source is None or not getattr(t.source, "task", None):
            return None
        tid, seen = t.source.task, seen + 1
    return None


def _swept_label(tasks: Mapping[str, Any], ids: Sequence[str], tid: str) -> str:
    """'tau_min 0.05': the parameters whose values differ across a sweep's tasks, as this task has them."""
    keys = sorted({k for i in ids for k in tasks[i].params})
    differ = [k for k in keys if len({repr(tasks[i].params.get(k)) for i in ids}) > 1]
    t = tasks[tid]
    if not differ and t.skeleton is not None and len({repr(tasks[i].skeleton) for i in ids}) > 1:
        return t.skeleton.name
    if not differ:
        return t.label
    parts = []
    for k in differ[:2]:
        v = t.params.get(k)
        parts.append(f"{k} {v:g}" if isinstance(v, float) else f"{k} {v}")
    return ", ".join(parts)


def _character_label(t: Any) -> str:
    if t.skeleton is not None:
        return t.skeleton.name
    return "source"


def plan_videos(videos: Sequence[VideoSpec], err: Err, mark_line: Callable[[tuple], int | None],
                tasks: Mapping[str, Any], groups: Mapping[str, list[str]], comparisons: Sequence[Any],
                ref: Callable[[str, tuple], list[str]], job_title: str) -> list[PlannedVideo]:
    """Resolve the `videos:` list. `ref(value, path)`: task ids of a task or group id (raises the
    job's unknown-id error); `mark_line(path)`: the line of a data path."""
    out: list[PlannedVideo] = []
    seen: dict[str, int] = {}
    by_cid = {c.id: c for c in comparisons}
    for i, v in enumerate(videos):
        base = ("videos", i)
        if v.id in seen:
            raise err(f"duplicate video id '{v.id}' (first at videos[{seen[v.id]}])", base + ("id",))
        seen[v.id] = i
        pv = PlannedVideo(id=v.id, title=v.title or job_title, width=v.size[0], height=v.size[1], fps=float(v.fps),
                          max_mb=float(v.max_mb), anonymous=v.anonymous, transition=v.transition, sections=[],
                          line=mark_line(base), max_mb_line=mark_line(base + ("max_mb",)) or mark_line(base))
        known = 0.0
        for j, s in enumerate(v.sections):
            path = base + ("sections", j)
            ps = _plan_section(s, path, err, tasks, groups, by_cid, ref)
            ps.line = mark_line(path)
            secs = ps.seconds
            if secs is None:
                lengths = [task_seconds(tasks, c.task) for c in ps.cells if c.task]
                if lengths and all(x is not None for x in lengths):
                    secs = max(lengths) * ps.repeat / ps.speed  # type: ignore[type-var]
            if secs is not None:
                if secs > pv.max_seconds():
                    raise err(f"section {j + 1} ({s.kind}) lasts {secs:.1f} s, longer than max_mb "
                              f"{pv.max_mb:g} allows at the lowest readable rate ({pv.min_kbps():.0f} kbit/s "
                              f"at {pv.width}x{pv.height}, {pv.fps:g} fps: {pv.max_seconds():.0f} s in all); "
                              "shorten it (seconds, repeat, speed) or raise max_mb", path)
                known += secs
            pv.sections.append(ps)
        if known > pv.max_seconds():
            raise err(f"the sections of video '{v.id}' last at least {known:.1f} s, longer than max_mb {pv.max_mb:g} "
                      f"allows at the lowest readable rate ({pv.max_seconds():.0f} s); raise max_mb or drop sections",
                      base + ("max_mb",) if "max_mb" in v.model_fields_set else base)
        out.append(pv)
    return out


def _plan_section(s: SectionSpec, path: tuple, err: Err, tasks: Mapping[str, Any],
                  groups: Mapping[str, list[str]], by_cid: Mapping[str, Any],
                  ref: Callable[[str, tuple], list[str]]) -> PlannedSection:
    required, optional = _KIND_KEYS[s.kind]
    given = set(s.model_fields_set) - {"kind", "title", "caption"}
    for k in sorted(required - given):
        raise err(f"a '{s.kind}' section needs '{k}'", path)
    for k in sorted(given - required - optional):
        takes = ", ".join(sorted(required | optional | {"title", "caption"}))
        raise err(f"'{k}' is not a key of a '{s.kind}' section; it takes: {takes}", path + (k,), key=True)
    caption = s.caption or ""
    if s.kind in ("title", "text"):
        text = s.text or ""
        if not text.strip():
            raise err(f"a '{s.kind}' section needs a non-empty 'text'", path + ("text",))
        return PlannedSection(kind=s.kind, title=s.title or text, caption=caption, text=text,
                              subtitle=s.subtitle or "", seconds=float(s.seconds or DEFAULT_SECONDS[s.kind]))
    common = dict(seconds=float(s.seconds) if s.seconds else None, repeat=s.repeat, speed=float(s.speed))
    if s.kind == "comparison":
        c = by_cid.get(s.comparison)
        if c is None:
            import difflib

            hint = difflib.get_close_matches(str(s.comparison), list(by_cid), n=1)
            raise err(f"unknown comparison {s.comparison!r}" + (f" (did you mean '{hint[0]}'?)" if hint else "")
                      + (f"; expected one of: {', '.join(by_cid)}" if by_cid else "; this job has no comparisons"),
                      path + ("comparison",))
        rows = list(c.rows)
        if s.rows:
            for r in s.rows:
                if r > len(rows):
                    raise err(f"comparison '{c.id}' has {len(rows)} row(s); row {r} does not exist", path + ("rows",))
            rows = [rows[r - 1] for r in s.rows]
        cols = max(len(cells) for _, cells in rows)
        cells = []
        for _, row in rows:
            for k in range(cols):
                tid = row[k] if k < len(row) else None
                label = c.columns[k] if k < len(c.columns) else (tasks[tid].label if tid else "")
                cells.append(PlannedCell(tid, label))
        return PlannedSection(kind="comparison", title=s.title or c.title, caption=caption, rows=len(rows), cols=cols,
                              cells=cells, row_labels=[lbl for lbl, _ in rows] if len(rows) > 1 else [],
                              comparison=c.id, **common)
    ids = ref(str(s.task), path + ("task",))
    if s.kind == "clip":
        if len(ids) != 1:
            raise err(f"'{s.task}' names {len(ids)} tasks (a sweep or samples); a clip shows one: name one of "
                      f"{', '.join(ids[:4])}{', ...' if len(ids) > 4 else ''}", path + ("task",))
        t = tasks[ids[0]]
        return PlannedSection(kind="clip", title=s.title or t.label, caption=caption or (t.params.get("prompt") or ""),
                              cells=[PlannedCell(ids[0], t.label)], **common)
    if s.kind == "sweep":
        if len(ids) < 2:
            raise err(f"'{s.task}' is one task, not a sweep: a sweep section shows the tasks a `sweep:` or "
                      "`samples:` made from one entry", path + ("task",))
        cells = [PlannedCell(tid, _swept_label(tasks, ids, tid)) for tid in ids]
        if s.source:
            src = tasks[ids[0]].source
            if src is None or not getattr(src, "task", None):
                raise err(f"'{s.task}' has no source task to show (source: true)", path + ("source",))
            cells.insert(0, PlannedCell(src.task, "source"))
        first = tasks[ids[0]]
        return PlannedSection(kind="sweep", title=s.title or f"{s.task}: {cells[-1].label.split(' ')[0]} sweep",
                              caption=caption or (first.params.get("prompt") or ""), cols=len(cells), cells=cells,
                              **common)
    # gallery: one motion on several characters
    if len(ids) != 1:
        raise err(f"'{s.task}' names {len(ids)} tasks; a gallery starts from one motion", path + ("task",))
    cells = [PlannedCell(ids[0], _character_label(tasks[ids[0]]))]
    for k, tgt in enumerate(s.targets or []):
        for tid in ref(tgt, path + ("targets", k)):
            cells.append(PlannedCell(tid, _character_label(tasks[tid])))
    return PlannedSection(kind="gallery", title=s.title or "One motion, several characters", caption=caption,
                          cols=len(cells), cells=cells, **common)
