"""The schema of job files (`jobs/*.yaml`): pydantic models of every key, with its type, range and
default, and the facts about keys the resolver needs (which task keys may be swept, task kinds,
id slugs, render colours). Only shapes and values: paths, references and sweeps are resolved by
flowcore.batch.jobfile.resolve.

Defaults of model parameters come from flowcore.base.defaults (one place, shared with the CLI).
"""

from __future__ import annotations

import re
from typing import Annotated, Any, Literal, Mapping, Sequence, Union

from pydantic import (
    AfterValidator,
    BeforeValidator,
    BaseModel,
    ConfigDict,
    Field,
    StrictBool,
    StrictFloat,
    StrictInt,
    StrictStr,
    model_validator,
)

from flowcore.base import defaults as D
from flowcore.batch.jobfile.executor_schema import ExecutorBlock
from flowcore.batch.study_server_platforms import StudyPlatform
from flowcore.batch.video_schema import VideoSpec

SLUG_PATTERN = r"[a-z0-9][a-z0-9_-]*"
SLUG_RE = re.compile(rf"^{SLUG_PATTERN}$")
#: Derived ids (sweeps/samples) may carry a '.' from a number, e.g. `edit__tau_min-0.1`. They still
#: start with [a-z0-9], so a derived id can never be '.' or '..'.
DERIVED_RE = re.compile(r"^[a-z0-9][a-z0-9_.-]*$")
MAX_ID_LEN = 64
MAX_DERIVED_ID_LEN = 200
MOTION_SUFFIXES = (".bvh", ".bvh.gz", ".npz", ".npy")  # .npy: HumanML3D / KIT / 263 / MDM (issue 22)
TASK_KINDS = ("generate", "edit", "retarget", "edit_retarget", "import")
MAX_EXPANDED_TASKS = 10_000
PLOT_KINDS = ("contacts", "trajectory", "speed")

DEFAULT_CRITERIA: dict[str, tuple[str, str]] = {
    "preservation": (
        "Source preservation",
        "Which motion better keeps the parts of the source motion that the text does not ask to change?",
    ),
    "accuracy": ("Edit accuracy", "Which motion better matches the target text?"),
    "quality": ("Overall quality", "Which motion looks more natural and smooth overall?"),
}


def _check_slug(value: str) -> str:
    if not SLUG_RE.match(value) or len(value) > MAX_ID_LEN:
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
    backend: Literal["auto", "gl", "raster"] = "auto"  # who draws: renderer.settings.BACKENDS (auto: raster on CPU GL)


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
    backend: Literal["auto", "gl", "raster"] | None = None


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


def _member(v: Any) -> Any:
    """One error for a bad `member` (a plain union would report one per branch)."""
    if v is None or (isinstance(v, int) and not isinstance(v, bool) and v >= 0) or (isinstance(v, str) and v):
        return v
    raise ValueError(f"member must be a sample index (0, 1, ...) or a member name (sample00_rep00), got {v!r}")


Member = Annotated[Any, BeforeValidator(_member)]


class ImportTask(_TaskBase):
    """An existing motion file (a baseline's output, a mocap clip), optionally cropped in time."""

    kind: Literal["import"]
    source: StrictStr
    topology: StrictStr | None = None  # topology map name or YAML file, for BVH with other joint names
    prompt: StrictStr | None = None  # what the motion shows (used as an edit's source prompt)
    start: CropStart = 0.0  # seconds
    seconds: CropSeconds | None = None
    up: Literal["auto", "y", "z"] = "auto"  # BVH up axis (flowcore.motion.upaxis): auto-detect, as is, or Z-up
    # issue 22, flowcore.motion.formats (docs/FORMATS.md): the file's format (auto: from content), its frame
    # rate where the format has none, a length factor, the SMPL model folder, a 263 model's mean/std, one member
    format: StrictStr = "auto"
    fps: Annotated[float, Field(ge=1, le=1000)] | None = None
    scale: Annotated[float, Field(gt=0)] | None = None
    body_model: StrictStr | None = None
    mean: StrictStr | None = None
    std: StrictStr | None = None
    member: Member = None  # of a multi-motion file (MDM results.npy): index or name


Task = Annotated[
    Union[GenerateTask, EditTask, RetargetTask, EditRetargetTask, ImportTask], Field(discriminator="kind")
]
TASK_MODELS: dict[str, type[_TaskBase]] = {
    "generate": GenerateTask, "edit": EditTask, "retarget": RetargetTask,
    "edit_retarget": EditRetargetTask, "import": ImportTask,
}
#: Fields that cannot be swept (structure, not parameters).
UNSWEEPABLE = {"id", "kind", "source", "sweep", "samples", "render", "label", "method"}


def sweepable(kind: str, key: str) -> bool:
    """Whether `key` may be swept for a task of `kind`: parameters yes, structure no. A retarget
    task's `method` (flow / copy / copy_ik / copy_floor) is a parameter: sweep it to put baselines beside the model."""
    model = TASK_MODELS.get(kind) if isinstance(kind, str) else None
    if model is None or key not in model.model_fields:
        return False
    return key not in UNSWEEPABLE or (kind == "retarget" and key == "method")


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
    platform: StudyPlatform | None = None  # recruitment (`flowreel study serve`): prolific | mturk | sona | link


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
    executor: ExecutorBlock = ExecutorBlock()  # where tasks run (flowcore.batch.jobfile.executor_schema)
    videos: list[VideoSpec] = []  # supplementary videos (flowcore.batch.video_schema, flowcore.batch.videos)
