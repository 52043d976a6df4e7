"""Job files: a typed schema for `jobs/*.yaml` and the resolved, expanded task plan.

A job file lists model tasks (generate, edit, retarget, edit_retarget), `import` tasks that bring an
existing motion file in (a baseline's output, a mocap clip), comparison pages and user studies. Tasks
name each other by id. This module only reads and checks: it never runs a model or renders.

Why the care with locations: a job file is hand-written, so every problem (unknown key, wrong type,
unknown reference, cycle, duplicate id, unreadable file, tag that would construct an object) is a
`JobError` that names the file, line and column and says what was expected. YAML is composed into
nodes by libyaml's C parser with PyYAML's composer (bounded: at most MAX_YAML_NODES nodes and
MAX_YAML_DEPTH levels; control characters are refused first), converted to plain data by hand
(only null/bool/int/float/str scalars, plain mappings and sequences are allowed) while recording each node's start mark, and
pydantic's error locations are mapped back to those marks.

Expansion: `samples: N` (seeds seed..seed+N-1) and `sweep:` blocks (cartesian product of the listed
values) turn one task into several with derived ids, e.g. `edit-sad__tau_min-0.1__sample-1`. A task
whose `source` names an expanded task is expanded once per member (the member's suffix is appended).
Comparisons that name an expanded task get one cell per member; study items must name one output.

Paths in a job file are relative to the job file; `${data_root}` is replaced by the data root
(`--data-root`, else $FLOWREEL_DATA_ROOT, else `../shared/data` beside the repository). Outputs live in
`<output root>/<job output>/`; ids are slugs and `safe_output_path` refuses anything that would land
outside (`..`, absolute paths, symlinks pointing out).
"""

from __future__ import annotations

import difflib
import graphlib
import json
import math
import os
import re
import types
import typing
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal, Mapping, Sequence, Union

import yaml
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    StrictBool,
    StrictFloat,
    StrictInt,
    StrictStr,
    ValidationError,
    model_validator,
)

from flowcore.base import defaults as D
from flowcore.base.errors import InputError, JobError

SLUG_PATTERN = r"[a-z0-9][a-z0-9_-]*"
_SLUG_RE = re.compile(rf"^{SLUG_PATTERN}$")
#: Derived ids (sweeps/samples) may carry a '.' from a number, e.g. `edit__tau_min-0.1`. They still
#: start with [a-z0-9], so a derived id can never be '.' or '..'.
_DERIVED_RE = re.compile(r"^[a-z0-9][a-z0-9_.-]*$")
MAX_ID_LEN = 64
MAX_DERIVED_ID_LEN = 200
MOTION_SUFFIXES = (".bvh", ".bvh.gz", ".npz")
TASK_KINDS = ("generate", "edit", "retarget", "edit_retarget", "import")
MAX_JOB_BYTES = 4 * 1024 * 1024
MAX_YAML_NODES = 100_000
MAX_EXPANDED_TASKS = 10_000
#: Deepest nesting of lists/mappings (the schema needs 6; the composer is recursive).
MAX_YAML_DEPTH = 64
PLOT_KINDS = ("contacts", "trajectory", "speed")

DEFAULT_CRITERIA: dict[str, tuple[str, str]] = {
    "preservation": (
        "Source preservation",
        "Which motion better keeps the parts of the source motion that the text does not ask to change?",
    ),
    "accuracy": ("Edit accuracy", "Which motion better matches the target text?"),
    "quality": ("Overall quality", "Which motion looks more natural and smooth overall?"),
}


# --------------------------------------------------------------------------------------------------
# Errors with line and column
# --------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Mark:
    """A 1-based line/column in a job file."""

    line: int
    column: int


def job_error(message: str, file: str | Path | None, mark: Mark | None = None) -> JobError:
    """A JobError whose text reads `file:line:col: message` (the column is kept on `.column`)."""
    exc = JobError(message, file, mark.line if mark else None)
    exc.column = mark.column if mark else None  # type: ignore[attr-defined]
    if file is not None and mark is not None:
        exc.args = (f"{file}:{mark.line}:{mark.column}: {message}",)
    return exc


# --------------------------------------------------------------------------------------------------
# Safe YAML with marks
# --------------------------------------------------------------------------------------------------

class _TooManyNodes(Exception):
    def __init__(self, mark, message: str):
        self.mark = mark
        self.message = message


if getattr(yaml, "__with_libyaml__", False):
    from yaml._yaml import CParser as _CParser

    class _Base(yaml.composer.Composer, _CParser, yaml.constructor.SafeConstructor, yaml.resolver.Resolver):
        """libyaml's C scanner and parser (about 10x faster than PyYAML's pure-Python one on a large
        file), with PyYAML's Python composer, so that nesting depth is bounded by Python's recursion
        limit (a RecursionError, reported) instead of the C stack, and nodes can be counted."""

        def __init__(self, stream):
            _CParser.__init__(self, stream)
            yaml.composer.Composer.__init__(self)
            yaml.constructor.SafeConstructor.__init__(self)
            yaml.resolver.Resolver.__init__(self)
else:  # pragma: no cover - PyYAML without libyaml
    _Base = yaml.SafeLoader


class _MarkLoader(_Base):
    """Composes nodes only; constructing is done by `_to_data` with an allow-list of tags. Stops
    composing after MAX_YAML_NODES nodes (time and memory grow with them)."""

    _composed = 0
    _depth = 0

    def compose_node(self, parent, index):
        self._composed += 1
        if self._composed > MAX_YAML_NODES:
            raise _TooManyNodes(self.peek_event().start_mark, f"document too large: more than {MAX_YAML_NODES} values")
        if self._depth >= MAX_YAML_DEPTH:
            raise _TooManyNodes(self.peek_event().start_mark, f"nested more than {MAX_YAML_DEPTH} levels deep; "
                                "job files need a few levels")
        self._depth += 1
        try:
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1


_TAG = "tag:yaml.org,2002:"
_SCALAR_TAGS = {_TAG + t for t in ("null", "bool", "int", "float", "str")}


class SourceMap:
    """Start marks of every value (and every mapping key) of a loaded document, by data path."""

    def __init__(self) -> None:
        self.values: dict[tuple, Mark] = {}
        self.keys: dict[tuple, Mark] = {}

    def value(self, path: tuple) -> Mark | None:
        """Mark of the value at `path`, else of the nearest enclosing value that exists."""
        for n in range(len(path), -1, -1):
            if path[:n] in self.values:
                return self.values[path[:n]]
        return None

    def key(self, path: tuple) -> Mark | None:
        """Mark of the mapping key at `path` (falls back to the value mark)."""
        return self.keys.get(path) or self.value(path)


def _mark(node: yaml.Node) -> Mark:
    return Mark(node.start_mark.line + 1, node.start_mark.column + 1)


def load_yaml(text: str, file: str | Path | None = None) -> tuple[Any, SourceMap]:
    """Parse one YAML document safely into plain data plus a SourceMap.

    Rejects: tags other than null/bool/int/float/str/map/seq (so `!!python/object` and friends are
    errors, not objects), duplicate keys, non-text keys, recursive aliases and alias bombs.
    Merge keys (`<<: *defaults`) are allowed. Timestamps stay text.
    """
    bad = _UNPRINTABLE_RE.search(text)
    if bad is not None:  # yaml's reader would raise a ReaderError without a line
        line = text.count("\n", 0, bad.start()) + 1
        col = bad.start() - (text.rfind("\n", 0, bad.start()) + 1) + 1
        raise job_error(f"control character {bad.group()!r} is not allowed in a job file (a NUL byte? "
                        "a binary file?); expected text", file, Mark(line, col))
    loader = _MarkLoader(text)
    try:
        try:
            node = loader.get_single_node()
        except RecursionError:
            raise job_error(f"nested too deeply (more than {MAX_YAML_DEPTH} levels expected at most)",
                            file) from None
        except _TooManyNodes as exc:
            raise job_error(exc.message, file, Mark(exc.mark.line + 1, exc.mark.column + 1)) from None
        except yaml.MarkedYAMLError as exc:
            m = exc.problem_mark or exc.context_mark
            mark = Mark(m.line + 1, m.column + 1) if m else None
            raise job_error(f"invalid YAML: {exc.problem or exc.context}", file, mark) from None
        except yaml.YAMLError as exc:
            raise job_error(f"invalid YAML: {exc}", file) from None
        smap = SourceMap()
        if node is None:
            return None, smap
        budget = [MAX_YAML_NODES]
        try:
            data = _to_data(loader, node, (), smap, file, budget, set())
        except RecursionError:
            raise job_error(f"nested too deeply (more than {MAX_YAML_DEPTH} levels expected at most)",
                            file) from None
        return data, smap
    finally:
        loader.dispose()


#: Characters YAML refuses (C0 controls but tab/newline/CR, DEL, C1 but NEL, surrogates, U+FFFE/F).
_UNPRINTABLE_RE = re.compile("[\x00-\x08\x0b\x0c\x0e-\x1f\x7f-\x84\x86-\x9f\ud800-\udfff\ufffe\uffff]")


def _to_data(loader, node, path, smap, file, budget, active) -> Any:
    if len(path) > MAX_YAML_DEPTH:
        raise job_error(f"nested more than {MAX_YAML_DEPTH} levels deep; job files need a few levels",
                        file, _mark(node))
    budget[0] -= 1
    if budget[0] < 0:
        raise job_error(f"document too large: more than {MAX_YAML_NODES} values after expanding aliases",
                        file, _mark(node))
    if id(node) in active:
        raise job_error("recursive alias: a value contains itself", file, _mark(node))
    smap.values[path] = _mark(node)
    if isinstance(node, yaml.MappingNode):
        if node.tag != _TAG + "map":
            raise job_error(f"tag '{node.tag}' is not allowed here; expected a plain mapping", file, _mark(node))
        try:
            loader.flatten_mapping(node)  # resolves `<<` merge keys
        except yaml.MarkedYAMLError as exc:
            raise job_error(f"invalid merge key: {exc.problem}", file, _mark(node)) from None
        active.add(id(node))
        out: dict[str, Any] = {}
        first: dict[str, Mark] = {}
        for knode, vnode in node.value:
            if not isinstance(knode, yaml.ScalarNode) or knode.tag not in _SCALAR_TAGS:
                raise job_error("mapping keys must be plain text", file, _mark(knode))
            key = loader.construct_object(knode)
            if not isinstance(key, str):
                raise job_error(f"key {knode.value!r} must be text (quote it: '{knode.value}')", file, _mark(knode))
            if key in out:
                m = first[key]
                raise job_error(f"duplicate key '{key}' (first given at line {m.line}, column {m.column})",
                                file, _mark(knode))
            first[key] = _mark(knode)
            smap.keys[path + (key,)] = _mark(knode)
            out[key] = _to_data(loader, vnode, path + (key,), smap, file, budget, active)
        active.discard(id(node))
        return out
    if isinstance(node, yaml.SequenceNode):
        if node.tag != _TAG + "seq":
            raise job_error(f"tag '{node.tag}' is not allowed here; expected a plain list", file, _mark(node))
        active.add(id(node))
        items = [_to_data(loader, v, path + (i,), smap, file, budget, active) for i, v in enumerate(node.value)]
        active.discard(id(node))
        return items
    # scalar
    if node.tag == _TAG + "timestamp":
        return node.value
    if node.tag not in _SCALAR_TAGS:
        raise job_error(f"tag '{node.tag}' is not allowed; job files hold only text, numbers, booleans, "
                        "null, lists and mappings", file, _mark(node))
    try:
        value = loader.construct_object(node)
    except yaml.YAMLError as exc:
        raise job_error(f"invalid value: {exc}", file, _mark(node)) from None
    if isinstance(value, float) and not math.isfinite(value):
        raise job_error(f"number must be finite, got {node.value}", file, _mark(node))
    return value


# --------------------------------------------------------------------------------------------------
# Schema
# --------------------------------------------------------------------------------------------------

def _check_slug(value: str) -> str:
    if not _SLUG_RE.match(value) or len(value) > MAX_ID_LEN:
        raise ValueError(
            f"expected a slug: lowercase letters, digits, '-' and '_', starting with a letter or digit, "
            f"at most {MAX_ID_LEN} characters (got {value!r})"
        )
    return value


Slug = Annotated[StrictStr, AfterValidator(_check_slug)]
Solver = Literal[D.SOLVERS]  # type: ignore[valid-type]  (the one list: flowcore.base.defaults)
Heading = Literal[D.HEADINGS]  # type: ignore[valid-type]
RetargetMethod = Literal[D.RETARGET_METHODS]  # type: ignore[valid-type]
Scalar = Union[StrictBool, StrictInt, StrictFloat, StrictStr]
Weight = Annotated[float, Field(ge=0.0, le=50.0)]
#: What a torch generator takes, with room for the +k of samples and batch members.
Seed = Annotated[int, Field(ge=0, le=D.MAX_SEED)]
MAX_SAMPLES = 1000


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


def _even(v: int | None) -> int | None:
    if v is not None and v % 2:
        raise ValueError(f"must be even (H.264 with yuv420p needs even sizes), got {v}")
    return v


#: Okabe & Ito's colour-blind-safe palette, in the order methods get it (`ours` is always the first
#: colour, other methods take the rest in order of first appearance in the job).
OKABE_ITO = ("#0072B2", "#E69F00", "#009E73", "#D55E00", "#CC79A7", "#56B4E9", "#000000", "#F0E442")
RENDER_STYLES = ("stick", "mannequin", "mesh")
MESH_SUFFIXES = (".obj", ".glb", ".gltf", ".ply", ".stl", ".off")
_HEX_RE = re.compile(r"^#(?:[0-9a-fA-F]{3}|[0-9a-fA-F]{6})$")


def _check_color(value: str) -> str:
    """'#rrggbb', '#rgb' or a named colour (matplotlib / CSS names such as `orange`, `tab:blue`)."""
    if _HEX_RE.match(value):
        return value
    try:
        from matplotlib.colors import to_rgb

        to_rgb(value)
    except (ValueError, ImportError):
        raise ValueError(f"expected a colour ('#rrggbb', '#rgb' or a name such as 'orange'), got {value!r}") from None
    return value


Color = Annotated[StrictStr, AfterValidator(_check_color)]
PosterFrame = Union[Literal["first", "middle"], Annotated[StrictInt, Field(ge=0, le=10_000_000)]]
Distance = Union[Literal["auto"], Annotated[float, Field(gt=0, le=100_000)]]
Azimuth = Annotated[float, Field(ge=-360.0, le=360.0)]
Elevation = Annotated[float, Field(ge=-89.0, le=89.0)]


class RenderSpec(_Model):
    """Render settings (turned into the renderer's RenderSettings by the runner)."""

    width: Annotated[int, Field(ge=16, le=4096), AfterValidator(_even)] = 512
    height: Annotated[int, Field(ge=16, le=4096), AfterValidator(_even)] = 512
    fps: Annotated[float, Field(gt=0, le=240)] | None = 30.0  # null: the motion's own fps
    video: bool = True
    poster: bool = True
    filmstrip: Annotated[int, Field(ge=0, le=64)] = 8  # frames in the filmstrip; 0 = none
    camera: Literal["follow", "fixed", "orbit"] = "follow"
    shadows: bool = True
    floor: bool = True
    style: Literal["stick", "mannequin", "mesh"] = "stick"
    mesh: StrictStr | None = None  # style mesh: a mesh file in the skeleton's T-pose (skinned, fitted to it)
    colors: dict[StrictStr, Color] = {}  # method -> colour; methods not named get the Okabe-Ito palette
    azimuth: Azimuth = 30.0  # degrees around +Y; 0 = in front of a +Z-facing character
    elevation: Elevation = 15.0  # degrees above the horizon
    distance: Distance = "auto"  # cm from the look-at point; auto = framed on the clip (or the row)
    labels: bool = True  # the task's label drawn in the video
    caption: Literal["prompt", "label", "none"] = "prompt"  # text across the top of the video
    counter: bool = True  # frame counter drawn in the video (top right)
    poster_frame: PosterFrame = "first"  # first | middle | a frame index of the video (clamped)


class RenderOverride(_Model):
    """Per-task (or per-comparison) overrides of RenderSpec (absent keys inherit the job's
    `defaults.render`; `colors` entries are added to the inherited ones)."""

    width: Annotated[int, Field(ge=16, le=4096), AfterValidator(_even)] | None = None
    height: Annotated[int, Field(ge=16, le=4096), AfterValidator(_even)] | None = None
    fps: Annotated[float, Field(gt=0, le=240)] | None = None
    video: bool | None = None
    poster: bool | None = None
    filmstrip: Annotated[int, Field(ge=0, le=64)] | None = None
    camera: Literal["follow", "fixed", "orbit"] | None = None
    shadows: bool | None = None
    floor: bool | None = None
    style: Literal["stick", "mannequin", "mesh"] | None = None
    mesh: StrictStr | None = None
    colors: dict[StrictStr, Color] | None = None
    color: Color | None = None  # this task's colour (wins over `colors`)
    azimuth: Azimuth | None = None
    elevation: Elevation | None = None
    distance: Distance | None = None
    labels: bool | None = None
    caption: Literal["prompt", "label", "none"] | None = None
    counter: bool | None = None
    poster_frame: PosterFrame | None = None


class ComparisonRender(RenderOverride):
    """A comparison's `render:`: RenderOverride keys that style the page's videos. Per-task outputs
    (`video`, `filmstrip`) and one colour for every cell (`color`) are task keys, refused here."""

    @model_validator(mode="after")
    def _page_keys(self):
        if self.style == "mesh":
            raise ValueError("style mesh is a task (or defaults) key: it needs the task's `mesh` file")
        for k in ("video", "filmstrip", "color", "mesh"):
            if getattr(self, k) is not None:
                raise ValueError(f"'{k}' is a task key; a comparison's render takes the styling keys "
                                 "(style, colors, camera, azimuth, elevation, distance, labels, caption, counter, "
                                 "poster_frame, width, height, fps, shadows, floor, poster)")
        return self


def merge_render(base: Mapping[str, Any], override: Mapping[str, Any] | None) -> dict[str, Any]:
    """`base` (a resolved render dict) with the non-null keys of `override`; `colors` maps merge."""
    out = dict(base)
    for k, v in (override or {}).items():
        if v is None:
            continue
        out[k] = {**out.get("colors", {}), **v} if k == "colors" else v
    return out


def method_colors(methods: Sequence[str], given: Mapping[str, str]) -> dict[str, str]:
    """Method -> colour: `given` first, then the Okabe-Ito palette (`ours` gets its first colour,
    the other methods the next unused ones in the order given)."""
    out = dict(given)
    free = [c for c in OKABE_ITO if c.lower() not in {v.lower() for v in given.values()}] or list(OKABE_ITO)
    if "ours" in methods and "ours" not in out:
        out["ours"] = OKABE_ITO[0]
        free = [c for c in free if c != OKABE_ITO[0]] or list(OKABE_ITO)
    k = 0
    for m in methods:
        if m not in out:
            out[m] = free[k % len(free)]
            k += 1
    return out


class GenerateDefaults(_Model):
    """Values from flowcore.base.defaults.GENERATE (shared with `flowreel generate`)."""

    seconds: Annotated[float, Field(gt=0, le=3600)] = D.GENERATE.seconds
    w_text: Weight = D.GENERATE.w_text
    w_skel: Weight = D.GENERATE.w_skel
    steps: Annotated[int, Field(ge=1, le=10_000)] = D.GENERATE.steps
    solver: Solver = D.GENERATE.solver  # type: ignore[assignment]
    heading: Heading = D.GENERATE.heading  # type: ignore[assignment]


class EditDefaults(_Model):
    """FlowEdit text edits (paper Sec. Motion Editing). Values from flowcore.base.defaults.EDIT
    (shared with `flowreel edit` and flowcore.model.api)."""

    tau_min: Annotated[float, Field(ge=0.0, lt=1.0)] = D.EDIT.tau_min
    w_src: Weight = D.EDIT.w_src
    w_tgt: Weight = D.EDIT.w_tgt
    w_skel: Weight = D.EDIT.w_skel
    n_avg: Annotated[int, Field(ge=1, le=64)] = D.EDIT.n_avg
    steps: Annotated[int, Field(ge=1, le=10_000)] = D.EDIT.steps


class RetargetDefaults(_Model):
    """FlowEdit retargeting (paper Sec. Motion Retargeting). Values from flowcore.base.defaults.RETARGET
    (shared with `flowreel retarget` and flowcore.model.api)."""

    tau_min: Annotated[float, Field(ge=0.0, lt=1.0)] = D.RETARGET.tau_min
    w_skel: Weight = D.RETARGET.w_skel
    w_text: Weight = D.RETARGET.w_text
    steps: Annotated[int, Field(ge=1, le=10_000)] = D.RETARGET.steps
    floor: StrictBool = D.RETARGET.floor  # keep the source's foot heights over the floor


class Defaults(_Model):
    model: StrictStr = "default"  # "default" (the shipped model) or a checkpoint path
    skeleton: StrictStr = "default"  # default | preset | T-pose BVH | character folder
    seed: Seed = D.SEED
    # steps / solver: every kind's own default (`generate.steps`, `edit.steps`, ...) unless given here
    steps: Annotated[int, Field(ge=1, le=10_000)] | None = None
    solver: Solver | None = None
    postprocess: bool = D.POSTPROCESS
    generate: GenerateDefaults = GenerateDefaults()
    edit: EditDefaults = EditDefaults()
    retarget: RetargetDefaults = RetargetDefaults()
    render: RenderSpec = RenderSpec()


class _TaskBase(_Model):
    id: Slug
    label: StrictStr | None = None  # display name on pages
    method: Annotated[StrictStr, Field(min_length=1, max_length=64)] | None = None  # for studies
    render: RenderOverride | None = None
    sweep: dict[StrictStr, Annotated[list[Scalar], Field(min_length=1)]] | None = None


#: A crop of a source clip, in seconds (Motion.cropped). Whether `start` lies inside the clip is
#: checked when the source is loaded, at run time.
CropStart = Annotated[float, Field(ge=0, le=86_400)]
CropSeconds = Annotated[float, Field(gt=0, le=86_400)]


class _SourceCrop(_Model):
    """`start` (seconds into the source, default 0) and `seconds` (duration, default: to the end)."""

    start: CropStart = 0.0
    seconds: CropSeconds | None = None


class _ModelTask(_TaskBase):
    seed: Seed | None = None
    samples: Annotated[int, Field(ge=1, le=MAX_SAMPLES)] = 1
    model: StrictStr | None = None
    steps: Annotated[int, Field(ge=1, le=10_000)] | None = None
    solver: Solver | None = None
    postprocess: bool | None = None


class GenerateTask(_ModelTask):
    kind: Literal["generate"]
    prompt: StrictStr
    frames: Annotated[int, Field(ge=2, le=100_000)] | None = None
    seconds: Annotated[float, Field(gt=0, le=3600)] | None = None
    skeleton: StrictStr | None = None
    w_text: Weight | None = None
    w_skel: Weight | None = None
    heading: Heading | None = None

    @model_validator(mode="after")
    def _one_length(self):
        if self.frames is not None and self.seconds is not None:
            raise ValueError("give either 'frames' or 'seconds', not both")
        return self


class EditTask(_ModelTask, _SourceCrop):
    kind: Literal["edit"]
    source: StrictStr
    source_prompt: StrictStr | None = None
    prompt: StrictStr
    tau_min: Annotated[float, Field(ge=0.0, lt=1.0)] | None = None
    w_src: Weight | None = None
    w_tgt: Weight | None = None
    w_skel: Weight | None = None
    n_avg: Annotated[int, Field(ge=1, le=64)] | None = None


class RetargetTask(_ModelTask, _SourceCrop):
    kind: Literal["retarget"]
    #: `flow` (the model) or a model-free baseline (flowcore.motion.baselines); shown as `ours` / `copy` /
    #: `copy_ik` / `copy_floor` on pages and in studies.
    method: RetargetMethod = D.RETARGET.method  # type: ignore[assignment]
    source: StrictStr
    target_skeleton: StrictStr
    prompt: StrictStr = ""  # text on both FlowEdit branches (paper default: empty)
    tau_min: Annotated[float, Field(ge=0.0, lt=1.0)] | None = None
    w_skel: Weight | None = None
    w_text: Weight | None = None
    floor: StrictBool | None = None  # the feet keep the source's height over the floor (flow only)


class EditRetargetTask(_ModelTask, _SourceCrop):
    kind: Literal["edit_retarget"]
    source: StrictStr
    source_prompt: StrictStr | None = None
    prompt: StrictStr
    target_skeleton: StrictStr
    tau_min: Annotated[float, Field(ge=0.0, lt=1.0)] | None = None
    w_src: Weight | None = None
    w_tgt: Weight | None = None
    w_skel: Weight | None = None
    n_avg: Annotated[int, Field(ge=1, le=64)] | None = None


class ImportTask(_TaskBase):
    """An existing motion file (a baseline's output, a mocap clip), optionally cropped in time."""

    kind: Literal["import"]
    source: StrictStr
    topology: StrictStr | None = None  # topology map name or YAML file, for BVH with other joint names
    prompt: StrictStr | None = None  # what the motion shows (used as an edit's source prompt)
    start: CropStart = 0.0  # seconds
    seconds: CropSeconds | None = None
    up: Literal["auto", "y", "z"] = "auto"  # BVH up axis (flowcore.motion.upaxis): auto-detect, as is, or Z-up


Task = Annotated[
    Union[GenerateTask, EditTask, RetargetTask, EditRetargetTask, ImportTask], Field(discriminator="kind")
]
_TASK_MODELS: dict[str, type[_TaskBase]] = {
    "generate": GenerateTask, "edit": EditTask, "retarget": RetargetTask,
    "edit_retarget": EditRetargetTask, "import": ImportTask,
}
#: Fields that cannot be swept (structure, not parameters).
_UNSWEEPABLE = {"id", "kind", "source", "sweep", "samples", "render", "label", "method"}


def _sweepable(kind: str, key: str) -> bool:
    """Whether `key` may be swept for a task of `kind`: parameters yes, structure no. A retarget
    task's `method` (flow / copy / copy_ik / copy_floor) is a parameter: sweep it to put baselines beside the model."""
    model = _TASK_MODELS.get(kind) if isinstance(kind, str) else None
    if model is None or key not in model.model_fields:
        return False
    return key not in _UNSWEEPABLE or (kind == "retarget" and key == "method")


class ComparisonRow(_Model):
    label: StrictStr | None = None
    cells: Annotated[list[StrictStr | None], Field(min_length=1)]

    @model_validator(mode="before")
    @classmethod
    def _from_list(cls, data):
        return {"cells": data} if isinstance(data, list) else data


class Comparison(_Model):
    id: Slug
    title: StrictStr | None = None
    description: StrictStr | None = None
    columns: list[StrictStr] | None = None
    rows: Annotated[list[ComparisonRow], Field(min_length=1)]
    plots: list[Literal["contacts", "trajectory", "speed"]] = list(PLOT_KINDS)
    metrics: bool = True
    camera: Literal["shared", "per-clip"] = "shared"  # shared: one camera distance/height per row
    render: ComparisonRender | None = None  # styling of this page's videos (over each task's render)


class Criterion(_Model):
    id: Slug
    label: StrictStr | None = None
    question: StrictStr | None = None


class StudyItem(_Model):
    a: StrictStr
    b: StrictStr
    source: StrictStr | None = None  # shown above the pair (needed for "source preservation")
    prompt: StrictStr | None = None  # target text shown to participants; default: a's prompt
    source_prompt: StrictStr | None = None


class AttentionChecks(_Model):
    repeat: bool = True  # one pair shown twice with sides swapped: answers must agree
    obvious: bool = True  # a real clip vs its frozen first frame: the real one must win
    criteria: list[Slug] | None = None  # criteria checked; default: "quality" if present, else all


class StudyRender(_Model):
    """How study clips are rendered (absent keys inherit the job's `defaults.render`). Study clips
    never show labels, task ids, methods or frame counters; `caption: prompt` draws the item's
    target prompt (the same on both sides), `badges` the A/B letters."""

    width: Annotated[int, Field(ge=16, le=4096), AfterValidator(_even)] | None = None
    height: Annotated[int, Field(ge=16, le=4096), AfterValidator(_even)] | None = None
    fps: Annotated[float, Field(gt=0, le=240)] | None = None
    camera: Literal["follow", "fixed"] | None = None
    shadows: bool | None = None
    floor: bool | None = None
    caption: Literal["none", "prompt"] = "none"
    badges: bool = True


class Study(_Model):
    id: Slug = "study"
    title: StrictStr | None = None
    instructions: StrictStr | None = None
    items: Annotated[list[StudyItem], Field(min_length=1)]
    criteria: list[Union[Slug, Criterion]] = list(DEFAULT_CRITERIA)
    sets: Annotated[int, Field(ge=1, le=100)] = 1
    items_per_set: Annotated[int, Field(ge=1)] | None = None
    seed: Seed = 0  # recorded only: sides, order and checks come from a secret in private/key.json
    attention: AttentionChecks = AttentionChecks()
    render: StudyRender = StudyRender()


class JobFile(_Model):
    version: Literal[1] = 1
    name: Slug | None = None
    title: StrictStr | None = None
    description: StrictStr | None = None
    output: StrictStr | None = None  # folder under the output root; default: the job name
    defaults: Defaults = Defaults()
    tasks: Annotated[list[Task], Field(min_length=1)]
    comparisons: list[Comparison] = []
    study: Study | None = None
    studies: list[Study] = []


# --------------------------------------------------------------------------------------------------
# Resolved plan
# --------------------------------------------------------------------------------------------------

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
        value = Path(__file__).resolve().parents[2].parent / "shared" / "data"
    return Path(value).expanduser().resolve()


def skeleton_presets() -> tuple[str, ...]:
    """Preset names (bone-length scalings of the model's default skeleton) from their data file,
    flowcore/motion/topologies/presets.yaml, read by flowcore.motion.presets."""
    from flowcore.motion.presets import list_presets

    return tuple(list_presets())


_VAR_RE = re.compile(r"\$\{([^}]*)\}")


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
# Loading and resolving
# --------------------------------------------------------------------------------------------------

def load_job(path: str | Path, data_root: str | Path | None = None) -> Job:
    """Read, validate, expand and resolve a job file. Raises JobError with file:line:col."""
    path = Path(path)
    raw = _read_limited(path, MAX_JOB_BYTES, "job file", JobError)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise JobError(f"job file is not UTF-8 text (byte {exc.start})", path) from None
    return parse_job(text, path, data_root)


def _file_kind(st: os.stat_result) -> str:
    """What a non-regular file is, in words (for errors)."""
    import stat

    m = st.st_mode
    if stat.S_ISDIR(m):
        return "a folder"
    if stat.S_ISFIFO(m):
        return "a named pipe (FIFO)"
    if stat.S_ISCHR(m):
        return "a character device"
    if stat.S_ISBLK(m):
        return "a block device"
    if stat.S_ISSOCK(m):
        return "a socket"
    return "not a regular file"


def _read_limited(path: Path, limit: int, what: str, error=InputError) -> bytes:
    """The bytes of a regular file of at most `limit` bytes. The kind and size are checked before
    reading (a FIFO, /dev/zero or a folder is refused without opening it for reading), and at most
    limit + 1 bytes are read (a file that grows meanwhile cannot make us read more)."""
    try:
        st = path.stat()
    except FileNotFoundError:
        raise error(f"cannot read {what}: no such file", path) from None
    except OSError as exc:
        raise error(f"cannot read {what}: {exc.strerror or exc}", path) from None
    import stat

    if not stat.S_ISREG(st.st_mode):
        raise error(f"{what} is {_file_kind(st)}; expected a regular file", path)
    if st.st_size > limit:
        raise error(f"{what} is {st.st_size} bytes, larger than the {limit // 1024 // 1024} MiB limit", path)
    try:
        with open(path, "rb") as fh:
            raw = fh.read(limit + 1)
    except OSError as exc:
        raise error(f"cannot read {what}: {exc.strerror or exc}", path) from None
    if len(raw) > limit:
        raise error(f"{what} is larger than the {limit // 1024 // 1024} MiB limit", path)
    return raw


def _sniff(path: Path, head: bytes) -> str | None:
    """Whether the first bytes of a motion / checkpoint file fit its suffix; a problem in words, else
    None. Catches, at validation, a `.bvh` that is something else (a symlink to /etc/passwd) without
    quoting any of it."""
    name = path.name.lower()
    if not head:
        return "is empty"
    if name.endswith(".gz") or head[:2] == b"\x1f\x8b":
        return None if head[:2] == b"\x1f\x8b" else "is not gzip data"
    if name.endswith(".npz"):
        return None if head[:2] == b"PK" else "is not a .npz (zip) file"
    if name.endswith(".bvh"):
        text = head.lstrip(b"\xef\xbb\xbf \t\r\n")
        return None if text[:9].upper() == b"HIERARCHY" else "is not a BVH file (it does not begin with HIERARCHY)"
    return None


def parse_job(text: str, file: str | Path, data_root: str | Path | None = None) -> Job:
    """Like load_job for text already read; `file` names it in errors and anchors relative paths."""
    return _Resolver(text, Path(file), resolve_data_root(data_root)).run()


def _fmt_loc(loc: tuple) -> str:
    out = ""
    for p in loc:
        out += f"[{p}]" if isinstance(p, int) else (("." if out else "") + str(p))
    return out or "(top level)"


def _unwrap(tp):
    """Strip Annotated/Optional down to the interesting type(s)."""
    while True:
        origin = typing.get_origin(tp)
        if origin is Annotated:
            tp = typing.get_args(tp)[0]
            continue
        if origin in (Union, types.UnionType):
            args = [a for a in typing.get_args(tp) if a is not type(None)]
            if len(args) == 1:
                tp = args[0]
                continue
        return tp


def _model_for(loc: tuple) -> type[BaseModel] | None:
    """The pydantic model whose field `loc[-1]` is (best effort, for 'did you mean' hints)."""
    cur: Any = JobFile
    for part in loc[:-1]:
        cur = _unwrap(cur)
        if isinstance(cur, type) and issubclass(cur, BaseModel):
            if isinstance(part, str) and part in cur.model_fields:
                cur = cur.model_fields[part].annotation
                continue
            return None
        origin = typing.get_origin(cur)
        args = typing.get_args(cur)
        if origin is list and isinstance(part, int):
            cur = args[0]
            inner = _unwrap(cur)
            if typing.get_origin(inner) is Union:
                cur = inner
            continue
        if origin is Union and isinstance(part, str):
            match = [a for a in args if isinstance(a, type) and issubclass(a, BaseModel)
                     and (part == a.__name__ or _TASK_MODELS.get(part) is a)]
            if match:
                cur = match[0]
                continue
            return None
        return None
    cur = _unwrap(cur)
    return cur if isinstance(cur, type) and issubclass(cur, BaseModel) else None


def _data_path(data: Any, loc: tuple) -> tuple:
    """Map a pydantic loc onto the data: drop union tags/model names that are not data keys."""
    out: list = []
    cur = data
    for part in loc:
        if isinstance(cur, dict) and isinstance(part, str) and part in cur:
            out.append(part)
            cur = cur[part]
        elif isinstance(cur, list) and isinstance(part, int) and 0 <= part < len(cur):
            out.append(part)
            cur = cur[part]
        elif isinstance(cur, dict) and isinstance(part, str) and part == loc[-1]:
            out.append(part)  # a missing or unknown key: keep it for the message
            break
    return tuple(out)


class _Resolver:
    def __init__(self, text: str, file: Path, data_root: Path):
        self.text = text
        self.file = file
        self.dir = file.resolve().parent
        self.data_root = data_root
        self.smap = SourceMap()

    # ---- errors
    def err(self, message: str, path: tuple = (), key: bool = False) -> JobError:
        mark = self.smap.key(path) if key else self.smap.value(path)
        return job_error(message, self.file, mark)

    def _pydantic_error(self, data: Any, exc: ValidationError, prefix: tuple = (), remap=None) -> JobError:
        lines: list[str] = []
        first: tuple[Mark | None, str] | None = None
        errors = exc.errors(include_url=False)
        for e in errors[:6]:
            loc = prefix + tuple(e["loc"])
            if remap:
                loc = remap(loc)
            dpath = _data_path(data, loc)
            where = _fmt_loc(dpath)
            etype = e["type"]
            if etype == "extra_forbidden":
                key = dpath[-1] if dpath else "?"
                model = _model_for(loc)
                allowed = sorted(model.model_fields) if model else []
                hint = difflib.get_close_matches(str(key), allowed, n=1)
                msg = f"unknown key '{key}'" + (f" (did you mean '{hint[0]}'?)" if hint else "")
                if allowed:
                    msg += f"; expected one of: {', '.join(allowed)}"
                mark = self.smap.key(dpath)
            elif etype == "missing":
                parent = dpath[:-1] if dpath and dpath[-1] == loc[-1] else dpath
                msg = f"missing required key '{loc[-1]}' in {_fmt_loc(parent)}"
                where = ""
                mark = self.smap.value(parent)
            elif etype in ("union_tag_invalid", "union_tag_not_found"):
                msg = (f"{where}: 'kind' must be one of {', '.join(TASK_KINDS)}"
                       + (f" (got {e['ctx'].get('tag')!r})" if etype == "union_tag_invalid" else " (missing)"))
                where = ""
                mark = self.smap.value(dpath + ("kind",))
            else:
                text = e["msg"]
                if text.startswith("Value error, "):
                    text = text[len("Value error, "):]
                got = e.get("input")
                if etype not in ("value_error",) and not isinstance(got, (dict, list)):
                    text += f" (got {got!r})"
                msg = f"{where}: {text}" if where else text
                where = ""
                mark = self.smap.value(dpath)
            if where:
                msg = f"{where}: {msg}"
            if first is None:
                first = (mark, msg)
            loc_txt = f"line {mark.line}, column {mark.column}: " if mark else ""
            lines.append(loc_txt + msg)
        assert first is not None
        message = first[1]
        if len(errors) > 1:
            more = "\n  ".join(lines[1:])
            message += f"\n  {len(errors) - 1} more problem(s):\n  {more}"
        return job_error(message, self.file, first[0])

    # ---- path helpers
    def subst(self, value: str, path: tuple) -> str:
        def rep(m: re.Match) -> str:
            if m.group(1) == "data_root":
                return str(self.data_root)
            raise self.err(f"unknown variable '${{{m.group(1)}}}'; the only variable is ${{data_root}}", path)
        return _VAR_RE.sub(rep, value)

    def file_path(self, value: str, path: tuple, what: str, suffixes: tuple[str, ...] | None = None,
                  directory: bool = False) -> Path:
        p = Path(self.subst(value, path)).expanduser()
        if not p.is_absolute():
            p = self.dir / p
        p = Path(os.path.normpath(p))
        if directory:
            if not p.is_dir():
                raise self.err(f"{what}: folder not found: {p}", path)
            if not os.access(p, os.R_OK | os.X_OK):
                raise self.err(f"{what}: folder is not readable: {p}", path)
            return p
        if suffixes and not p.name.lower().endswith(suffixes):
            raise self.err(f"{what}: expected a {' / '.join(suffixes)} file, got {value!r}", path)
        if not p.is_file():
            raise self.err(f"{what}: {self._not_a_file(p, value)}", path)
        try:
            with open(p, "rb") as fh:
                head = fh.read(64)
        except OSError as exc:
            raise self.err(f"{what}: cannot read {p}: {exc.strerror or exc}", path) from None
        if suffixes and set(suffixes) & set(MOTION_SUFFIXES + (".safetensors",)):
            problem = _sniff(p, head)
            if problem:
                link = f" ({p} is a symlink to {p.resolve()})" if p.is_symlink() else ""
                raise self.err(f"{what}: {p} {problem}{link}; its contents are not shown", path)
        return p

    def _not_a_file(self, p: Path, value: str) -> str:
        """Why `p` is not a usable file, in words: what it is, or that it is missing (with how to set
        the data root when the path is under it)."""
        try:
            st = p.stat()
        except OSError:
            st = None
        if st is not None:
            return f"{p} is {_file_kind(st)}; expected a regular file"
        if p.is_symlink():
            return f"{p} is a broken symlink (to {os.readlink(p)})"
        return f"file not found: {p}" + self._root_hint(p, value)

    def _root_hint(self, p: Path, value: str) -> str:
        """For a missing path under the data root: which root was used and how to set it."""
        if "${data_root}" not in value and not p.is_relative_to(self.data_root):
            return ""
        return (f" (the data root is {self.data_root}" + ("" if self.data_root.is_dir() else ", which does not exist")
                + "; set it with --data-root or $FLOWREEL_DATA_ROOT)")

    def skeleton(self, value: str, path: tuple, what: str) -> SkeletonRef:
        if value == "default":
            return SkeletonRef("default", "default")
        presets = skeleton_presets()
        if value in presets:
            return SkeletonRef("preset", value)
        looks_like_path = "/" in value or "." in value or "$" in value or "\\" in value
        if not looks_like_path:
            hint = difflib.get_close_matches(value, ("default",) + presets, n=1)
            raise self.err(
                f"{what}: unknown skeleton {value!r}" + (f" (did you mean '{hint[0]}'?)" if hint else "")
                + f"; expected 'default', a preset ({', '.join(presets)}), a T-pose .bvh/.bvh.gz "
                "file or a character folder", path)
        p = Path(self.subst(value, path)).expanduser()
        p = Path(os.path.normpath(p if p.is_absolute() else self.dir / p))
        if p.is_dir():
            p = self.file_path(value, path, what, directory=True)
            tpose = None
            for cand in (p.parent / "tpose" / f"{p.name}.bvh.gz", p.parent / "tpose" / f"{p.name}.bvh",
                         p / "tpose.bvh.gz", p / "tpose.bvh"):
                if cand.is_file():
                    tpose = str(cand)
                    break
            if tpose is None and not any(p.glob("*.bvh*")):
                raise self.err(f"{what}: character folder {p} has no T-pose (../tpose/{p.name}.bvh.gz or "
                               "tpose.bvh[.gz]) and no .bvh files", path)
            return SkeletonRef("character", p.name, str(p), tpose)
        if not p.exists() and not p.name.lower().endswith((".bvh", ".bvh.gz")):
            raise self.err(f"{what}: character folder not found: {p}" + self._root_hint(p, value)
                           + "; expected a character folder or a T-pose .bvh/.bvh.gz file", path)
        f = self.file_path(value, path, what, suffixes=(".bvh", ".bvh.gz"))
        return SkeletonRef("bvh", f.name, str(f))

    # ---- main
    def run(self) -> Job:
        data, self.smap = load_yaml(self.text, self.file)
        if not isinstance(data, dict):
            raise self.err("a job file must be a mapping with at least a 'tasks' list")
        vdata, placeholders = _with_sweep_placeholders(data)
        try:
            spec = JobFile.model_validate(vdata)
        except ValidationError as exc:
            def remap(loc: tuple) -> tuple:
                if len(loc) > 2 and loc[0] == "tasks" and isinstance(loc[1], int):
                    rest = loc[2:]
                    if rest and rest[0] in TASK_KINDS:
                        rest = rest[1:]
                    if rest and (loc[1], rest[0]) in placeholders:
                        return ("tasks", loc[1], "sweep", rest[0], 0) + tuple(rest[1:])
                return loc

            raise self._pydantic_error(data, exc, remap=remap) from None
        self.data = data
        name = spec.name or self._name_from_file()
        output = self._output(spec.output, name)
        d = spec.defaults
        if d.model != "default":
            self._model_path(d.model, ("defaults", "model"))
        if d.skeleton != "default":
            self.skeleton(d.skeleton, ("defaults", "skeleton"), "defaults.skeleton")
        tasks, groups = self._expand(spec)
        comparisons = [self._comparison(i, c, tasks, groups) for i, c in enumerate(spec.comparisons)]
        studies_spec = ([spec.study] if spec.study else []) + list(spec.studies)
        studies = []
        seen: dict[str, int] = {}
        for i, s in enumerate(studies_spec):
            base = ("study",) if (spec.study and i == 0) else ("studies", i - (1 if spec.study else 0))
            if s.id in seen:
                raise self.err(f"duplicate study id '{s.id}'", base + ("id",))
            seen[s.id] = i
            studies.append(self._study(base, s, tasks, groups))
        cids = {}
        for i, c in enumerate(comparisons):
            if c.id in cids:
                raise self.err(f"duplicate comparison id '{c.id}' (first at comparisons[{cids[c.id]}])",
                               ("comparisons", i, "id"))
            cids[c.id] = i
        return Job(name=name, title=spec.title or name, description=spec.description, file=self.file,
                   output=output, data_root=self.data_root, defaults=d, tasks=tasks, groups=groups,
                   comparisons=comparisons, studies=studies)

    def _name_from_file(self) -> str:
        stem = self.file.name
        for suf in (".yaml", ".yml"):
            if stem.lower().endswith(suf):
                stem = stem[: -len(suf)]
        name = re.sub(r"[^a-z0-9_-]+", "-", stem.lower()).strip("-_")[:MAX_ID_LEN] or "job"
        if not name[0].isalnum():
            name = "job-" + name
        return name

    def _output(self, value: str | None, name: str) -> str:
        if value is None:
            return name
        path = ("output",)
        if value.startswith(("/", "\\", "~")) or re.match(r"^[A-Za-z]:", value):
            raise self.err(f"output must be a folder relative to the output root, not an absolute path "
                           f"({value!r})", path)
        parts = [p for p in value.replace("\\", "/").split("/") if p not in ("", ".")]
        if not parts:
            raise self.err("output must name a folder (e.g. 'demo')", path)
        for p in parts:
            if p == "..":
                raise self.err(f"output may not contain '..' ({value!r}): outputs stay inside the output "
                               "root", path)
            if not _SLUG_RE.match(p):
                raise self.err(f"output folder names must be slugs ([a-z0-9][a-z0-9_-]*), got {p!r}", path)
        return "/".join(parts)

    def _model_path(self, value: str, path: tuple) -> str:
        if value == "default":
            return "default"
        p = Path(self.subst(value, path)).expanduser()
        p = Path(os.path.normpath(p if p.is_absolute() else self.dir / p))
        if p.is_dir():
            if not (p / "model.safetensors").is_file():
                raise self.err(f"checkpoint folder {p} has no model.safetensors", path)
            return str(p)
        return str(self.file_path(value, path, "model", suffixes=(".safetensors",)))

    def _expand(self, spec: JobFile) -> tuple[dict[str, PlannedTask], dict[str, list[str]]]:
        raw_tasks = self.data["tasks"]
        by_id: dict[str, int] = {}
        for i, t in enumerate(spec.tasks):
            if t.id in by_id:
                j = by_id[t.id]
                m = self.smap.value(("tasks", j, "id"))
                raise self.err(f"duplicate task id '{t.id}' (first used by tasks[{j}] at line {m.line if m else '?'})",
                               ("tasks", i, "id"))
            by_id[t.id] = i
        # Classify sources, find dependencies, reject cycles.
        deps: dict[str, set[str]] = {t.id: set() for t in spec.tasks}
        for i, t in enumerate(spec.tasks):
            src = getattr(t, "source", None)
            if src is None or t.kind == "import":
                continue
            if src in by_id:
                deps[t.id].add(src)
            elif (g := self._group_of(src, by_id)) is not None:
                deps[t.id].add(g)  # a derived id such as walk__sample-1: checked after expansion
            elif not self._looks_like_path(src):
                hint = difflib.get_close_matches(src, list(by_id), n=1)
                raise self.err(f"source: unknown task id {src!r}" + (f" (did you mean '{hint[0]}'?)" if hint else "")
                               + "; expected a task id or a .bvh / .bvh.gz / .npz file", ("tasks", i, "source"))
        try:
            order = list(graphlib.TopologicalSorter(deps).static_order())
        except graphlib.CycleError as exc:
            cycle = exc.args[1]
            i = by_id[cycle[0]]
            raise self.err(f"tasks form a cycle through their sources: {' -> '.join(cycle)}",
                           ("tasks", i, "source")) from None
        tasks: dict[str, PlannedTask] = {}
        groups: dict[str, list[str]] = {}
        origin: dict[str, int] = {}
        for gid in order:
            i = by_id[gid]
            members = self._expand_one(i, spec, raw_tasks[i], groups, tasks)
            groups[gid] = [m.id for m in members]
            for m in members:
                if m.id in tasks or (m.id in by_id and by_id[m.id] != i):
                    other = origin.get(m.id, by_id.get(m.id))
                    raise self.err(f"duplicate task id '{m.id}' after expanding sweeps/samples (also made by "
                                   f"tasks[{other}])", ("tasks", i, "id"))
                if len(m.id) > MAX_DERIVED_ID_LEN:
                    raise self.err(f"derived id '{m.id[:60]}...' is longer than {MAX_DERIVED_ID_LEN} "
                                   "characters; shorten the id or sweep fewer values", ("tasks", i, "id"))
                tasks[m.id] = m
                origin[m.id] = i
            if len(tasks) > MAX_EXPANDED_TASKS:
                raise self.err(f"the job expands into more than {MAX_EXPANDED_TASKS} tasks", ("tasks", i))
        # One colour per method across the job (defaults.render.colors, then the Okabe-Ito palette);
        # a task's own `color` or `colors` entry wins. The resolved colour is in the task's render dict.
        methods = list(dict.fromkeys(t.method for t in sorted(tasks.values(), key=lambda t: t.index)))
        palette = method_colors(methods, spec.defaults.render.colors)
        for t in tasks.values():
            colors = t.render.pop("colors", None) or {}
            t.render["color"] = t.render.get("color") or colors.get(t.method) or palette[t.method]
        # Fill prompts that default from the source (edits' source_prompt), in run order.
        for t in tasks.values():
            if t.kind in ("edit", "edit_retarget") and t.params.get("source_prompt") is None:
                sp = self._prompt_of(t.source, tasks)
                if sp is None:
                    raise self.err("source_prompt is required: the source "
                                   f"{t.source.file or t.source.task!r} has no prompt to default from",
                                   ("tasks", t.index))
                t.params["source_prompt"] = sp
        return tasks, groups

    @staticmethod
    def _group_of(ref: str, by_id: dict[str, int]) -> str | None:
        """The job-file id whose expansion would make the derived id `ref`, if any (longest match)."""
        if not _DERIVED_RE.match(ref):
            return None
        best = None
        for gid in by_id:
            if ref.startswith(gid + "__") and (best is None or len(gid) > len(best)):
                best = gid
        return best

    @staticmethod
    def _looks_like_path(s: str) -> bool:
        return "/" in s or "\\" in s or "." in s or "$" in s

    def _prompt_of(self, ref: MotionRef | None, tasks: dict[str, PlannedTask]) -> str | None:
        while ref is not None and ref.task is not None:
            t = tasks[ref.task]
            if t.kind in ("generate", "edit", "edit_retarget"):
                return t.params["prompt"]
            if t.kind == "import":
                return t.params.get("prompt")
            ref = t.source  # retarget: the motion's content is its source's
        return None

    def _expand_one(self, i: int, spec: JobFile, raw: dict, groups: dict[str, list[str]],
                    done: dict[str, PlannedTask]) -> list[PlannedTask]:
        task = spec.tasks[i]
        model_cls = _TASK_MODELS[task.kind]
        base = ("tasks", i)
        sweep = task.sweep or {}
        for key in sweep:
            if not _sweepable(task.kind, key):
                sweepable = sorted(k for k in model_cls.model_fields if _sweepable(task.kind, k))
                raise self.err(f"sweep: '{key}' cannot be swept for a {task.kind} task; sweepable keys: "
                               f"{', '.join(sweepable)}", base + ("sweep", key), key=True)
            if key in raw:
                raise self.err(f"'{key}' is given both as a value and in sweep; keep one",
                               base + ("sweep", key), key=True)
        # Count the members before building any: a product of sweeps, samples and source members.
        src = getattr(task, "source", None)
        factors = [(f"sweep {k}", len(v)) for k, v in sweep.items()]
        factors.append(("samples", getattr(task, "samples", 1)))
        if task.kind != "import" and src in groups:
            factors.append((f"members of source '{src}'", len(groups[src])))
        n = 1
        for _, f in factors:
            n *= f
            if n > MAX_EXPANDED_TASKS:
                break
        if len(done) + n > MAX_EXPANDED_TASKS:
            prod = " x ".join(f"{f} ({what})" for what, f in factors if f != 1) or "1"
            total = "" if not done else f" after the {len(done)} tasks before it"
            raise self.err(f"task '{task.id}' expands into {prod} tasks{total}: more than the limit of "
                           f"{MAX_EXPANDED_TASKS} tasks in a job; sweep fewer values or split the job", base)
        combos: list[tuple[str, dict]] = [("", {})]
        for key, values in sweep.items():
            slugs = [_value_slug(v) for v in values]
            if len(set(slugs)) < len(slugs):
                slugs = [str(k) for k in range(len(values))]
            combos = [(suf + f"__{key}-{s}", {**ov, key: v}) for suf, ov in combos for s, v in zip(slugs, values)]
        # Validate every expanded variant (swept values get their type checks here).
        variants: list[tuple[str, Any]] = []
        for suf, ov in combos:
            d = {k: v for k, v in raw.items() if k != "sweep"}
            d.update(ov)
            try:
                variants.append((suf, model_cls.model_validate(d)))
            except ValidationError as exc:
                keys = list(sweep)

                def remap(loc, ov=ov, keys=keys):
                    if len(loc) > 2 and loc[2] in ov:
                        j = sweep[loc[2]].index(ov[loc[2]])
                        return base + ("sweep", loc[2], j) + tuple(loc[3:])
                    return loc

                raise self._pydantic_error(self.data, exc, prefix=base, remap=remap) from None
        d = spec.defaults
        out: list[PlannedTask] = []
        src_members: list[tuple[str, MotionRef | None]] = [("", None)]
        src = getattr(task, "source", None)
        if task.kind == "import":
            f = self.file_path(src, base + ("source",), "source", suffixes=MOTION_SUFFIXES)
            src_members = [("", MotionRef(file=str(f)))]
        elif src is not None:
            if src in groups:
                members = groups[src]
                if len(members) == 1:
                    src_members = [("", MotionRef(task=members[0]))]
                else:
                    src_members = [(m[len(src):], MotionRef(task=m)) for m in members]
            elif src in done:
                src_members = [("", MotionRef(task=src))]
            elif self._group_of(src, {g: 0 for g in groups}) is not None:
                g = self._group_of(src, {g: 0 for g in groups})
                hint = difflib.get_close_matches(src, groups[g], n=1)
                raise self.err(f"source: task '{g}' does not expand into {src!r}"
                               + (f" (did you mean '{hint[0]}'?)" if hint else "")
                               + f"; its tasks are: {', '.join(groups[g][:8])}", base + ("source",))
            else:
                f = self.file_path(src, base + ("source",), "source", suffixes=MOTION_SUFFIXES)
                src_members = [("", MotionRef(file=str(f)))]
        for (suf, t), (_, ov) in zip(variants, combos):
            samples = getattr(t, "samples", 1)
            where = {k: base + ("sweep", k, sweep[k].index(v)) for k, v in ov.items()}
            for k in range(samples):
                for inherited, ref in src_members:
                    tid = t.id + suf + (f"__sample-{k}" if samples > 1 else "") + inherited
                    if not _DERIVED_RE.match(tid):
                        raise self.err(f"derived id {tid!r} is not a valid id", base + ("id",))
                    out.append(self._resolve_task(i, t, d, tid, k, ref, where))
        return out

    def _resolve_task(self, i: int, t: Any, d: Defaults, tid: str, sample: int, ref: MotionRef | None,
                      swept: Mapping[str, tuple] | None = None) -> PlannedTask:
        base = ("tasks", i)
        swept = swept or {}

        def at(key: str) -> tuple:  # where a field's value is written: in the task or in its sweep list
            return swept.get(key, base + (key,))

        render = merge_render(d.render.model_dump(), t.render.model_dump() if t.render is not None else None)
        if render.get("mesh") is not None or render.get("style") == "mesh":
            tr = t.render
            if render.get("style") != "mesh" or render.get("mesh") is None:
                own = tr is not None and (tr.mesh is not None or tr.style is not None)
                raise self.err("render: `style: mesh` and `mesh: <file>` go together (a mesh file in the "
                               "skeleton's T-pose; other styles take no mesh)",
                               base + ("render",) if own else ("defaults", "render"))
            mpath = base + ("render", "mesh") if tr is not None and tr.mesh is not None else ("defaults", "render", "mesh")
            render["mesh"] = str(self.file_path(render["mesh"], mpath, "render.mesh", suffixes=MESH_SUFFIXES))
        method = _display_method(t)
        label = t.label or tid
        where = self.smap.value(base)
        if t.kind == "import":
            params = {"prompt": t.prompt, "topology": t.topology, "start": t.start, "seconds": t.seconds}
            if t.up != "auto":  # only when given: the default keeps earlier cache keys valid
                params["up"] = t.up
            if t.topology and self._looks_like_path(t.topology):
                params["topology"] = str(self.file_path(t.topology, at("topology"), "topology",
                                                        suffixes=(".yaml", ".yml")))
            return PlannedTask(id=tid, kind=t.kind, group=t.id, label=label, method=method, params=params,
                               render=render, source=ref, index=i, where=where)

        def pick(name: str, *fallbacks):
            v = getattr(t, name, None)
            if v is not None:
                return v
            for f in fallbacks:
                if f is not None:
                    return f
            return None

        seed = pick("seed", d.seed) + sample
        kind_steps = {"generate": d.generate.steps, "retarget": d.retarget.steps}.get(t.kind, d.edit.steps)
        common = {"seed": seed, "steps": pick("steps", d.steps, kind_steps),
                  # a transport integrates with Euler whatever is asked, and records what it used
                  "solver": pick("solver", d.solver, d.generate.solver) if t.kind == "generate" else D.TRANSPORT_SOLVER,
                  "postprocess": pick("postprocess", d.postprocess)}
        model = self._model_path(t.model, at("model")) if t.model else self._model_path(d.model, ("defaults", "model"))
        skel = None
        deps: tuple[str, ...] = (ref.task,) if ref and ref.task else ()
        # Each parameter of the kind's class (flowcore.base.defaults.TASK_PARAMS): the task's value, else
        # the job's `defaults.<kind>` one (edit_retarget: `edit`'s, the skeleton weight `retarget`'s),
        # else the class default. A task without a crop or a frame count gets none in its params.
        given: dict[str, Any] = {**common, **_crop_params(t)}
        if t.kind == "generate":
            if t.frames is not None:
                given["seconds"] = None
            skel = self.skeleton(t.skeleton or d.skeleton, at("skeleton") if t.skeleton else ("defaults", "skeleton"),
                                 "skeleton")
        else:
            skel = self.skeleton(t.target_skeleton, at("target_skeleton"), "target_skeleton") \
                if t.kind != "edit" else None
        cls = D.params_class(t.kind, getattr(t, "method", None))
        if cls is D.BaselineParams:  # no model, no sampling parameters; `model` still names the preset base skeleton
            given = _crop_params(t)
        kind_defaults = {"generate": (d.generate,), "edit": (d.edit,), "retarget": (d.retarget,),
                         "edit_retarget": (d.edit,)}[t.kind]
        for f in dataclasses.fields(cls):
            if f.name in given:
                continue
            fallbacks = [getattr(m, f.name, None) for m in kind_defaults]
            if t.kind == "edit_retarget" and f.name == "w_skel":
                fallbacks = [d.retarget.w_skel]
            v = pick(f.name, *fallbacks)
            if v is not None:
                given[f.name] = v
        params = cls(**given).to_params()
        return PlannedTask(id=tid, kind=t.kind, group=t.id, label=label, method=method, params=params,
                           render=render, source=ref, skeleton=skel, model=model, deps=deps, index=i,
                           where=where)

    def _ref(self, value: str, path: tuple, tasks: dict[str, PlannedTask], groups: dict[str, list[str]]) -> list[str]:
        if value in tasks:
            return [value]
        if value in groups:
            return groups[value]
        hint = difflib.get_close_matches(value, list(groups) + list(tasks), n=1)
        raise self.err(f"unknown task id {value!r}" + (f" (did you mean '{hint[0]}'?)" if hint else "")
                       + "; expected the id of a task in this job", path)

    def _comparison(self, i: int, c: Comparison, tasks, groups) -> PlannedComparison:
        base = ("comparisons", i)
        rows: list[tuple[str, list[str | None]]] = []
        width = None
        for r, row in enumerate(c.rows):
            cells: list[str | None] = []
            for k, cell in enumerate(row.cells):
                path = base + ("rows", r, "cells", k)
                dpath = _data_path(self.data, path)
                cells.extend([None] if cell is None else self._ref(cell, dpath, tasks, groups))
            if c.columns is not None and len(cells) != len(c.columns):
                raise self.err(f"row {r} has {len(cells)} cells (after expanding sweeps/samples) but "
                               f"'columns' lists {len(c.columns)} labels", _data_path(self.data, base + ("rows", r)))
            width = max(width or 0, len(cells))
            label = row.label or next((tasks[x].label for x in cells if x), f"row {r + 1}")
            rows.append((label, cells))
        columns = list(c.columns) if c.columns is not None else [f"{k + 1}" for k in range(width or 0)]
        return PlannedComparison(id=c.id, title=c.title or c.id, description=c.description, columns=columns,
                                 rows=rows, plots=list(dict.fromkeys(c.plots)), metrics=c.metrics,
                                 camera=c.camera, render={k: v for k, v in (c.render.model_dump() if c.render
                                                                            else {}).items() if v is not None})

    def _study(self, base: tuple, s: Study, tasks, groups) -> PlannedStudy:
        criteria: list[PlannedCriterion] = []
        for k, c in enumerate(s.criteria):
            cid = c if isinstance(c, str) else c.id
            default = DEFAULT_CRITERIA.get(cid)
            label = None if isinstance(c, str) else c.label
            question = None if isinstance(c, str) else c.question
            if default is None and (label is None or question is None):
                raise self.err(f"criterion '{cid}' is not a default one ({', '.join(DEFAULT_CRITERIA)}): give "
                               "it as {id, label, question}", base + ("criteria", k))
            criteria.append(PlannedCriterion(cid, label or default[0], question or default[1]))
        if len({c.id for c in criteria}) != len(criteria):
            raise self.err("criteria ids must be distinct", base + ("criteria",))
        items: list[PlannedItem] = []
        for k, it in enumerate(s.items):
            ipath = base + ("items", k)

            def one(value: str | None, key: str, ipath: tuple = ipath) -> str | None:
                if value is None:
                    return None
                ids = self._ref(value, ipath + (key,), tasks, groups)
                if len(ids) != 1:
                    raise self.err(f"{key}: '{value}' expands into {len(ids)} tasks ({', '.join(ids[:3])}, ...); "
                                   "a study item needs one output: name one of them", ipath + (key,))
                return ids[0]

            a, b, src = one(it.a, "a"), one(it.b, "b"), one(it.source, "source")
            if a == b:
                raise self.err("a and b are the same task; an A/B item needs two different outputs", ipath)
            ta, tb = tasks[a], tasks[b]
            if ta.method == tb.method:
                raise self.err(f"a and b both have method '{ta.method}'; set `method:` on the tasks so the "
                               "study can tell the methods apart", ipath)
            prompt = it.prompt if it.prompt is not None else ta.params.get("prompt") or None
            sp = it.source_prompt
            if sp is None:
                sp = ta.params.get("source_prompt")
            items.append(PlannedItem(a, b, ta.method, tb.method, src, prompt, sp))
        ids = [c.id for c in criteria]
        att = s.attention.criteria
        if att is None:
            att = ["quality"] if "quality" in ids else ids
        for k, cid in enumerate(att):
            if cid not in ids:
                raise self.err(f"attention criterion '{cid}' is not one of this study's criteria "
                               f"({', '.join(ids)})", base + ("attention", "criteria", k))
        if s.items_per_set is not None and s.items_per_set > len(items):
            raise self.err(f"items_per_set ({s.items_per_set}) is larger than the number of items ({len(items)})",
                           base + ("items_per_set",))
        return PlannedStudy(id=s.id, title=s.title or s.id, instructions=s.instructions, criteria=criteria,
                            items=items, sets=s.sets, items_per_set=s.items_per_set, seed=s.seed,
                            attention_repeat=s.attention.repeat, attention_obvious=s.attention.obvious,
                            attention_criteria=list(att),
                            render={k: v for k, v in s.render.model_dump().items() if v is not None})


def _display_method(t: Any) -> str:
    """The method name pages and studies show: the task's `method`, else `ours` (`reference` for
    imports); a retarget task's `flow` is `ours`, its baselines keep their names (copy, copy_ik, copy_floor)."""
    if t.kind == "retarget":
        return "ours" if t.method == "flow" else t.method
    return t.method or ("reference" if t.kind == "import" else "ours")


def _crop_params(t: Any) -> dict[str, float]:
    """`start` / `seconds` of a model task's source crop, only when given, so that tasks without a
    crop keep their cache keys; with one, changing it reruns the task."""
    out: dict[str, float] = {}
    if getattr(t, "start", 0.0):
        out["start"] = float(t.start)
    if getattr(t, "seconds", None) is not None and t.kind != "generate":
        out["seconds"] = float(t.seconds)
    return out


def _with_sweep_placeholders(data: dict) -> tuple[dict, set[tuple[int, str]]]:
    """A shallow copy of the document in which a task field given only in `sweep:` holds the
    sweep's first value, so that required fields (e.g. target_skeleton) may be swept. Every swept
    value is validated later, per expanded task."""
    tasks = data.get("tasks")
    if not isinstance(tasks, list):
        return data, set()
    out_tasks, marks = [], set()
    for i, t in enumerate(tasks):
        sweep = t.get("sweep") if isinstance(t, dict) else None
        kind = t.get("kind") if isinstance(t, dict) else None
        model = _TASK_MODELS.get(kind) if isinstance(kind, str) else None
        if isinstance(sweep, dict) and model is not None:
            t = dict(t)
            for k, values in sweep.items():
                if (_sweepable(t.get("kind"), k) and k not in t
                        and isinstance(values, list) and values):
                    t[k] = values[0]
                    marks.add((i, k))
        out_tasks.append(t)
    return {**data, "tasks": out_tasks}, marks


def _value_slug(v: Any) -> str:
    """A short, id-safe text for a swept value: 0.1 -> '0.1', True -> 'true', 'very sad' -> 'very-sad'."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v).replace("e+", "e").replace("inf", "x")
    text = str(v)
    if "/" in text or "\\" in text:  # a path: its last component without motion suffixes
        text = re.split(r"[/\\]", text.rstrip("/\\"))[-1]
        for suf in (".gz", ".bvh", ".npz"):
            if text.lower().endswith(suf):
                text = text[: -len(suf)]
    s = re.sub(r"[^a-z0-9.]+", "-", text.lower()).strip("-.")[:32].strip("-.")
    return s or "x"


# --------------------------------------------------------------------------------------------------
# Human-readable plan
# --------------------------------------------------------------------------------------------------

def plan_text(job: Job, output_root: str | Path | None = None) -> str:
    """The resolved plan as text (what `flowreel validate` prints)."""
    out_dir = Path(output_root or "out") / job.output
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
