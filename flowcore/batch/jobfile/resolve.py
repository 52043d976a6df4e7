"""Resolution of a job file into its plan: the loaded document is validated against the schema,
defaults are applied, `samples:` and `sweep:` blocks are expanded (flowcore.batch.jobfile.sweeps),
sources, comparison cells and study items are resolved as references to tasks (checked, with 'did you
mean' hints), tasks are ordered so that dependencies come first (cycles refused), and every path is
checked (flowcore.batch.jobfile.paths). Nothing is run or rendered here.

A task whose `source` names an expanded task is expanded once per member (the member's suffix is
appended). Comparisons that name an expanded task get one cell per member; study items must name one
output.
"""

from __future__ import annotations

import dataclasses
import difflib
import graphlib
import re
from pathlib import Path
from typing import Any, Mapping

from pydantic import ValidationError

from flowcore.base import defaults as D
from flowcore.batch.jobfile.marks import load_yaml
from flowcore.batch.jobfile.paths import PathResolver
from flowcore.batch.jobfile.plan import (
    Job,
    MotionRef,
    PlannedComparison,
    PlannedCriterion,
    PlannedItem,
    PlannedStudy,
    PlannedTask,
)
from flowcore.batch.jobfile.pydantic_errors import data_path, pydantic_error
from flowcore.batch.jobfile.schema import (
    DEFAULT_CRITERIA,
    DERIVED_RE,
    MAX_DERIVED_ID_LEN,
    MAX_EXPANDED_TASKS,
    MAX_ID_LEN,
    MESH_SUFFIXES,
    MOTION_SUFFIXES,
    SLUG_RE,
    TASK_KINDS,
    TASK_MODELS,
    Comparison,
    Defaults,
    JobFile,
    Study,
    merge_render,
    method_colors,
    sweepable,
)
from flowcore.batch.jobfile.sweeps import (
    SELECTOR_RE,
    matches,
    member_label,
    value_label,
    value_slug,
    with_sweep_placeholders,
)


class Resolver(PathResolver):
    """Resolves one job file's text (`file` names it in errors and anchors relative paths)."""

    def __init__(self, text: str, file: Path, data_root: Path):
        super().__init__(file, data_root)
        self.text = text
        self.coords: dict[str, dict[str, Any]] = {}  # member id -> its swept values (and `sample`)
        self.parts: dict[str, list[str]] = {}  # member id -> the label parts that tell it apart

    # ---- main
    def run(self) -> Job:
        data, self.smap = load_yaml(self.text, self.file)
        if not isinstance(data, dict):
            raise self.err("a job file must be a mapping with at least a 'tasks' list")
        vdata, placeholders = with_sweep_placeholders(data)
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

            raise pydantic_error(self.smap, self.file, data, exc, remap=remap) from None
        self.data = data
        name = spec.name or self._name_from_file()
        output = self._output(spec.output, name)
        d = spec.defaults
        if d.model != "default":
            self.model_path(d.model, ("defaults", "model"))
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
                   comparisons=comparisons, studies=studies, executor=spec.executor)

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
            if not SLUG_RE.match(p):
                raise self.err(f"output folder names must be slugs ([a-z0-9][a-z0-9_-]*), got {p!r}", path)
        return "/".join(parts)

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
            sel = SELECTOR_RE.match(src)
            if sel is not None and sel.group(1) in by_id:
                deps[t.id].add(sel.group(1))  # a member by its swept value: checked after expansion
            elif src in by_id:
                deps[t.id].add(src)
            elif (g := self._group_of(src, by_id)) is not None:
                deps[t.id].add(g)  # a derived id such as walk__sample-1: checked after expansion
            elif sel is not None or not self._looks_like_path(src):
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
        if not DERIVED_RE.match(ref):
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
        model_cls = TASK_MODELS[task.kind]
        base = ("tasks", i)
        sweep = task.sweep or {}
        for key in sweep:
            if not sweepable(task.kind, key):
                keys = sorted(k for k in model_cls.model_fields if sweepable(task.kind, k))
                raise self.err(f"sweep: '{key}' cannot be swept for a {task.kind} task; sweepable keys: "
                               f"{', '.join(keys)}", base + ("sweep", key), key=True)
            if key in raw:
                raise self.err(f"'{key}' is given both as a value and in sweep; keep one",
                               base + ("sweep", key), key=True)
        src = getattr(task, "source", None)
        file_prompts = self._file_members(task, raw, sweep, base)
        if file_prompts:  # an import of a whole multi-motion file: one member per motion, like a sweep
            sweep = {**sweep, "member": list(file_prompts)}
        # Count the members before building any: a product of sweeps, samples and source members.
        factors = [(f"sweep {k}", len(v)) for k, v in sweep.items()]
        factors.append(("samples", getattr(task, "samples", 1)))
        sel = SELECTOR_RE.match(src) if isinstance(src, str) else None
        if task.kind != "import" and (src in groups or (sel is not None and sel.group(1) in groups)):
            g = src if src in groups else sel.group(1)  # a selector picks some of them: at most all
            factors.append((f"members of source '{g}'", len(groups[g])))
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
            slugs = [value_slug(v) for v in values]
            if len(set(slugs)) < len(slugs):
                slugs = [str(k) for k in range(len(values))]
            combos = [(suf + f"__{key}-{s}", {**ov, key: v}) for suf, ov in combos for s, v in zip(slugs, values)]
        # Validate every expanded variant (swept values get their type checks here).
        variants: list[tuple[str, Any]] = []
        for suf, ov in combos:
            d = {k: v for k, v in raw.items() if k != "sweep"}
            d.update(ov)
            if file_prompts and "prompt" not in raw and file_prompts.get(ov.get("member")):
                d["prompt"] = file_prompts[ov["member"]]  # the member's own text (MDM `text`)
            try:
                variants.append((suf, model_cls.model_validate(d)))
            except ValidationError as exc:
                keys = list(sweep)

                def remap(loc, ov=ov, keys=keys):
                    if len(loc) > 2 and loc[2] in ov:
                        j = sweep[loc[2]].index(ov[loc[2]])
                        return base + ("sweep", loc[2], j) + tuple(loc[3:])
                    return loc

                raise pydantic_error(self.smap, self.file, self.data, exc, prefix=base, remap=remap) from None
        d = spec.defaults
        out: list[PlannedTask] = []
        src_members: list[tuple[str, MotionRef | None]] = [("", None)]
        src = getattr(task, "source", None)
        if sel is not None and task.kind != "import":
            members = self._ref(src, base + ("source",), done, groups)
            g = sel.group(1)
            src_members = ([("", MotionRef(task=members[0]))] if len(members) == 1
                           else [(m[len(g):], MotionRef(task=m)) for m in members])
        elif task.kind == "import":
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
            own = [value_label(key, v) for key, v in ov.items()]
            for k in range(samples):
                for inherited, ref in src_members:
                    tid = t.id + suf + (f"__sample-{k}" if samples > 1 else "") + inherited
                    if not DERIVED_RE.match(tid):
                        raise self.err(f"derived id {tid!r} is not a valid id", base + ("id",))
                    # What tells this member apart (for its label and for `id[value]` references):
                    # its own swept values, its sample, and the source member it was made from.
                    up = ref.task if inherited and ref is not None and ref.task else None
                    extra = ([f"sample {k}"] if samples > 1 else []) + (self.parts.get(up, []) if up else [])
                    self.coords[tid] = {**(self.coords.get(up, {}) if up else {}), **ov,
                                        **({"sample": k} if samples > 1 else {})}
                    self.parts[tid] = own + extra
                    label = member_label(t.label, t.id, own, extra)
                    out.append(self._resolve_task(i, t, d, tid, k, ref, label, where))
        return out

    def _file_members(self, task: Any, raw: dict, sweep: dict, base: tuple) -> dict[str, str | None]:
        """{member name: its text} when `task` imports a whole multi-motion file (no `member` given or
        swept; flowcore.motion.formats.load.file_members), else {}."""
        if task.kind != "import" or "member" in raw or "member" in sweep:
            return {}
        from flowcore.base.errors import InputError
        from flowcore.motion.formats.load import file_members

        fmt = raw.get("format", "auto")
        if fmt not in ("auto", "mdm"):
            return {}
        f = self.file_path(task.source, base + ("source",), "source", suffixes=MOTION_SUFFIXES)
        try:
            members = file_members(f, fmt)
        except InputError:  # an unreadable file fails its own task at run time, naming the file
            return {}
        return dict(members) if len(members) > 1 else {}

    def _resolve_task(self, i: int, t: Any, d: Defaults, tid: str, sample: int, ref: MotionRef | None,
                      label: str, swept: Mapping[str, tuple] | None = None) -> PlannedTask:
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
        where = self.smap.value(base)
        if t.kind == "import":
            params = {"prompt": t.prompt, "topology": t.topology, "start": t.start, "seconds": t.seconds}
            if t.up != "auto":  # only when given: the default keeps earlier cache keys valid
                params["up"] = t.up
            if t.format != "auto":
                from flowcore.motion.formats import formats

                readable = sorted(n for n, f in formats().items() if f.read is not None)
                if t.format not in readable:
                    raise self.err(f"format: unknown motion format {t.format!r}; expected auto or one of "
                                   f"{', '.join(readable)} (docs/FORMATS.md)", at("format"))
            if (t.mean is None) != (t.std is None):
                raise self.err("mean and std go together: give both (the model's normalisation files) or neither",
                               at("mean" if t.std is None else "std"))
            for k in ("format", "fps", "scale", "body_model", "mean", "std", "member"):  # issue 22, when given
                v = getattr(t, k, None)
                if v is not None and v != "auto":
                    params[k] = (str(self.file_path(v, at(k), k, directory=k == "body_model"))
                                 if k in ("body_model", "mean", "std") else v)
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
        model = self.model_path(t.model, at("model")) if t.model else self.model_path(d.model, ("defaults", "model"))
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
        sel = SELECTOR_RE.match(value)
        if sel is not None and sel.group(1) in groups:
            return self._select(value, sel.group(1), sel.group(2), path, groups)
        if sel is not None:
            value = sel.group(1)
        hint = difflib.get_close_matches(value, list(groups) + list(tasks), n=1)
        raise self.err(f"unknown task id {value!r}" + (f" (did you mean '{hint[0]}'?)" if hint else "")
                       + "; expected the id of a task in this job", path)

    def _select(self, value: str, group: str, selector: str, path: tuple, groups: dict[str, list[str]]) -> list[str]:
        """The members of `group` whose swept values fit `selector` (`to-char[BigVegas]`)."""
        members = groups[group]
        if not any(self.coords.get(m) for m in members):
            raise self.err(f"{value!r}: task '{group}' has no sweep or samples to pick from; name it as "
                           f"'{group}'", path)
        ids = [m for m in members if matches(selector, self.coords.get(m, {}))]
        if not ids:
            names = [f"{group}[{', '.join(self.parts.get(m) or [m])}]" for m in members]
            raise self.err(f"{value!r}: no member of '{group}' has the value {selector.strip()!r}; its members "
                           f"are: {', '.join(names[:8])}" + (" ..." if len(names) > 8 else ""), path)
        return ids

    def _comparison(self, i: int, c: Comparison, tasks, groups) -> PlannedComparison:
        base = ("comparisons", i)
        rows: list[tuple[str, list[str | None]]] = []
        width = None
        for r, row in enumerate(c.rows):
            cells: list[str | None] = []
            first_group = None  # a row led by a whole group is labelled by the group, not its first member
            for k, cell in enumerate(row.cells):
                path = base + ("rows", r, "cells", k)
                dpath = data_path(self.data, path)
                members = [None] if cell is None else self._ref(cell, dpath, tasks, groups)
                if first_group is None and not any(cells) and cell is not None:
                    first_group = cell if len(members) > 1 else ""
                cells.extend(members)
            if c.columns is not None and len(cells) != len(c.columns):
                raise self.err(f"row {r} has {len(cells)} cells (after expanding sweeps/samples) but "
                               f"'columns' lists {len(c.columns)} labels", data_path(self.data, base + ("rows", r)))
            width = max(width or 0, len(cells))
            label = row.label or first_group or next((tasks[x].label for x in cells if x), f"row {r + 1}")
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
