"""Default parameters of generate / edit / retarget: the one place both the command line and the
job files read them from.

Why one place: `flowreel retarget ...` and a `kind: retarget` job task must make the same motion
when nothing is overridden. The values are the paper's (100 integration steps, post-processing on,
Sec. Motion Editing / Motion Retargeting weights). `flowcore.batch.jobs` builds its pydantic default
models from these, `flowcore.cli.*` their argparse defaults, `flowcore.model.api` its keyword
defaults (`defaults.GENERATE.steps`, `defaults.EDIT.tau_min`, ...). The typed task parameters at the
end (`GenerateParams`, `EditParams`, ...) are what a job task's `params` are resolved with and what
`flowcore.model.api.run_task` takes.

Units: `seconds` is seconds of motion, `tau_min` is flow time in [0, 1) (the FlowEdit start time;
smaller = stronger change), weights are classifier-free guidance scales, `steps` solver steps.
This module imports nothing heavy: it is read by `flowreel --help`.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any, Mapping

SOLVERS = ("euler", "heun", "rk4")
TRANSPORT_SOLVER = "euler"  # FlowEdit (edit, retarget) always integrates with Euler steps (flowcore.model.flowedit)
# where a decoded motion takes its facing from: x_ret's root row ("ret", the paper) or x_gen's
# integrated root yaw velocity ("gen"); flowcore.model.features.decode_ret_fk
HEADINGS = ("ret", "gen")
VARIANTS = ("velocity", "x1")  # FlowEdit: the paper's velocity-difference rule, or the x1-difference one
RETARGET_METHODS = ("flow", "copy", "copy_ik", "copy_floor", "rule")  # the model, then the model-free baselines (flowcore.motion.baselines)

# Why FlowEdit defaults to the x1-difference rule: with an x1-predicting model the paper's velocity
# rule is de/dtau = (dx1 - e) / (1 - tau) for the edit e = y - x, i.e. e relaxes toward the
# prediction difference dx1 at a rate that diverges as tau -> 1, and the last Euler step (h / (1 - tau)
# = 1) sets e = dx1 outright. Its result is the predictions' difference near tau = 1 whatever tau_min
# is: measured on real Mixamo retargets, tau_min 0.99 still moved joints 2.2-3.0 cm (mean) away from
# the zero-transport decode. The x1 rule de/dtau = dx1 integrates to at most (1 - tau_min) max|dx1|
# and fades out continuously (0.015-0.023 cm at 0.99, 0.17-0.23 cm at 0.9), and it scored better
# against Mixamo's ground truth at every tau_min tried (tests/test_retarget_world.py, docs/RESULTS.md).
FLOWEDIT_VARIANT = "x1"

SEED = 0
#: Largest seed (job files and --seed): torch generators take signed 64-bit seeds, and samples /
#: batch members use seed + k, so 2^62 leaves room for every offset.
MAX_SEED = 2**62
POSTPROCESS = True  # foot locking + leg IK + smoothing (paper Sec. Motion Post-Processing)
#: torch intra-op threads of a process that runs the model (generate / edit / retarget commands and
#: the model phase of `flowreel run`). One thread, not torch's default of one per core: on the
#: shared 2-core machine a second thread gained little when idle and cost 2-3x per step as soon as
#: another process wanted a core (`python benchmarks/threads.py`, docs/RESULTS.md "Speed").
THREADS = 1
#: render worker processes of `flowreel run` (--jobs): two on the 2-core machine, so videos render
#: while the model runs and the comparison rows render two at a time (jobs/demo.yaml cold: 36.6 s
#: with 1, 29 s with 2; docs/RESULTS.md "Speed")
RENDER_JOBS = 2
#: where jobs write (--out-root of run, status, video, validate, study build): out/<job>/
OUT_ROOT = "out"
#: most generate tasks of a job that share one sampler run (`flowreel run --batch N`; same
#: checkpoint, length and sampler settings). 1 on this CPU, by measurement: a batch costs what its
#: rows cost alone (32 vs 37 ms per clip-evaluation), and while it runs the render workers wait, so
#: 64 tasks ran at 0.82 clips/s in batches of 8 against 0.86 one at a time, both ~4.3x the clips/s
#: of 64 single-task runs (benchmarks/runner_batch.py, docs/RESULTS.md "Speed"). Where a forward
#: pass of many rows is cheaper than its rows (a GPU), pass --batch 8 or more.
BATCH_TASKS = 1


@dataclass(frozen=True)
class GenerateDefaults:
    """Text-to-motion (paper: text guidance 2.0, skeleton 1.0). `seconds`: length when no frame
    count is given."""

    seconds: float = 4.0
    # RK4 x 10 (40 model evaluations; paper: RK4 x 100) with the shipped model (the scaled-v2 fine-tune):
    # independent judge (flowcore.evaluation.judge, 140 clips, seeds 2-3, not the seeds it was chosen
    # on) content 0.87 / 0.93, style 0.96 / 0.90, 25 of 28 turn clips turning the asked way (medians
    # +74 / -91 deg, real first 4 s +90 / -90); learned evaluator R@1 0.724 +- 0.007, FID 0.089 +- 0.005.
    # Chosen among euler x 20 / 40, rk4 x 10, w_text 2 / 3 / 4 and three models on seeds 0-1
    # (`python scripts/judge_sweep.py`, docs/RESULTS.md "Sampler and model, judged"); Euler x 20, the
    # earlier default, scores content 0.82 / 0.91 and style 0.86 / 0.85 with this model at half the cost.
    solver: str = "rk4"
    steps: int = 10
    w_text: float = 2.0
    w_skel: float = 1.0
    seed: int = SEED
    postprocess: bool = POSTPROCESS
    # Facing from x_gen's integrated root yaw velocity: the shipped model puts turns there and not in
    # x_ret's root row (the paper's decode). Independent judge, 70 clips (the step-9,004 model at
    # Euler x 20): turn prompts turning the asked way 0% -> 100% (medians +78 / -98 deg; real +95 / -93), content 0.63 / 0.71 -> 0.81 / 0.89,
    # style 0.87 / 0.81 -> 0.83 / 0.77; learned evaluator R@1 0.709 +- 0.007 -> 0.711 +- 0.007, FID
    # 0.104 +- 0.005 -> 0.105 +- 0.005. Cost: straight walks drift (+22..+45 deg per 4 s).
    # (`flowreel eval judge --heading ret|gen`, `flowreel eval generation --heading ...`; docs/RESULTS.md "Turns")
    heading: str = "gen"


@dataclass(frozen=True)
class TransportDefaults:
    """What every FlowEdit transport (edit, retarget, both) shares. `steps`: Euler steps over
    [tau_min, 1] (each one forward of the source and target branches)."""

    steps: int = 100
    n_avg: int = 1
    tail_steps: int = 0
    variant: str = FLOWEDIT_VARIANT
    seed: int = SEED
    postprocess: bool = POSTPROCESS


@dataclass(frozen=True)
class EditDefaults(TransportDefaults):
    """FlowEdit text edit (paper Sec. Motion Editing: text guidance 1.5 source / 3.5 target,
    skeleton 1.0, tau_min about 0.1)."""

    tau_min: float = 0.1
    w_src: float = 1.5
    w_tgt: float = 3.5
    w_skel: float = 1.0
    # 20 Euler steps over [tau_min, 1] (paper: 100): the same edit accuracy and within 3% of 100
    # steps' root-path preservation on 16 test edits, at a fifth of the cost
    # (`python benchmarks/sampling_quality.py edit`, docs/RESULTS.md "Speed")
    steps: int = 20


@dataclass(frozen=True)
class RetargetDefaults(TransportDefaults):
    """FlowEdit retargeting (paper Sec. Motion Retargeting: empty text, skeleton guidance 0.8,
    start step 5..40 of 100, i.e. tau_min 0.05..0.4). `method`: `flow` (the model) or a baseline.
    Text + skeleton at once (`edit_retarget`, `flowreel edit --target-skeleton`) takes its
    skeleton weight from here and the rest from EDIT."""

    # chosen on 20 Mixamo validation pairs among 0.5 / 0.7 / 0.9 (lowest mean world-frame MSE;
    # `flowreel eval retarget`, docs/RESULTS.md): the paper's 0.05-0.4 moved this model further from
    # Mixamo's ground truth than Copy is
    tau_min: float = 0.9
    w_skel: float = 0.8
    w_text: float = 0.0
    method: str = "flow"
    # 5 Euler steps over [0.9, 1]: mean MSE 1.0062 against 1.0061 for 100 steps on 24 test pairs,
    # the same median and win rate, at a twelfth of the model time (benchmarks/sampling_quality.py)
    steps: int = 5
    # the output's feet keep the source's height over the floor (flowcore.motion.baselines.keep_source_floor):
    # on Copy, world-frame MSE mean / median 1.381 / 0.676 -> 0.948 / 0.335 on the 200 test pairs; the
    # variant (per frame on contacts, 0.5 s smoothing) chosen on the 1,709 training and 150 validation
    # pairs (docs/RESULTS.md "Retargeting")
    floor: bool = True
    # the floor step is the build rule (flowcore.motion.retarget_rule.place_by_rule: path x (hip width +
    # leg length) ratio, height from ankle contact, legs re-solved) instead of keep_source_floor;
    # chosen on leave-characters-out validation folds (scripts/retarget_folds.py,
    # docs/results/retarget_folds.md; docs/RESULTS.md "Retargeting across builds")
    floor_rule: bool = True


GENERATE = GenerateDefaults()
EDIT = EditDefaults()
RETARGET = RetargetDefaults()


# --------------------------------------------------------------------------------------------------
# Task parameters: one typed object per task kind, shared by the job schema (flowcore.batch.jobs
# resolves a task's `params` field by field from these classes) and the model API
# (flowcore.model.api.run_task takes them), so that a parameter's name is written once, here.
# Field order is the order of a job task's `params` (run.json, task.json); cache keys sort keys.
# --------------------------------------------------------------------------------------------------

#: field metadata: the field is left out of `params` while it holds its default, so that a task that
#: does not use it keeps its earlier cache key (a generate task's `frames`, a source crop)
OMIT_DEFAULT = {"omit_default": True}


@dataclass(frozen=True)
class TaskParams:
    """Base of the task-parameter classes: conversion from and to a job task's `params` dict."""

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> "TaskParams":
        """The typed parameters of a `params` dict (keys of other kinds' parameters are ignored)."""
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in params.items() if k in names})

    def to_params(self) -> dict[str, Any]:
        """The `params` dict: every field, except OMIT_DEFAULT ones that hold their default."""
        out: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if f.metadata.get("omit_default") and v == f.default:
                continue
            out[f.name] = v
        return out


@dataclass(frozen=True)
class SamplerParams(TaskParams):
    """What every model task has (`solver`: a transport records TRANSPORT_SOLVER, what it integrates with)."""

    prompt: str = ""
    seed: int = SEED
    steps: int = GENERATE.steps
    solver: str = GENERATE.solver
    postprocess: bool = POSTPROCESS


@dataclass(frozen=True)
class GenerateParams(SamplerParams):
    """A generate task: `frames`, else `seconds` (the job default GENERATE.seconds)."""

    w_text: float = GENERATE.w_text
    w_skel: float = GENERATE.w_skel
    heading: str = field(default=GENERATE.heading, metadata=OMIT_DEFAULT)
    frames: int | None = field(default=None, metadata=OMIT_DEFAULT)
    seconds: float | None = field(default=None, metadata=OMIT_DEFAULT)


@dataclass(frozen=True)
class _SourcePrompt(TaskParams):
    """(A base of its own so that `source_prompt` comes first in an edit's `params`.)"""

    source_prompt: str | None = None


@dataclass(frozen=True)
class EditParams(SamplerParams, _SourcePrompt):
    """A text edit (`edit`): `source_prompt` -> `prompt`, skeleton kept; `start` / `seconds` crop the
    source (seconds; Motion.cropped)."""

    steps: int = EDIT.steps
    tau_min: float = EDIT.tau_min
    w_src: float = EDIT.w_src
    w_tgt: float = EDIT.w_tgt
    w_skel: float = EDIT.w_skel
    n_avg: int = EDIT.n_avg
    start: float = field(default=0.0, metadata=OMIT_DEFAULT)
    seconds: float | None = field(default=None, metadata=OMIT_DEFAULT)


@dataclass(frozen=True)
class EditRetargetParams(EditParams):
    """Text edit and retarget at once: the edit's weights, the retarget's skeleton weight."""

    w_skel: float = RETARGET.w_skel


@dataclass(frozen=True)
class RetargetParams(SamplerParams):
    """A `flow` retarget: the prompt (paper: empty) on both branches, skeleton guidance on both."""

    steps: int = RETARGET.steps
    tau_min: float = RETARGET.tau_min
    w_skel: float = RETARGET.w_skel
    w_text: float = RETARGET.w_text
    method: str = RETARGET.method
    floor: bool = RETARGET.floor
    start: float = field(default=0.0, metadata=OMIT_DEFAULT)
    seconds: float | None = field(default=None, metadata=OMIT_DEFAULT)


@dataclass(frozen=True)
class BaselineParams(TaskParams):
    """A model-free retarget (`method` copy / copy_ik): no sampling parameters."""

    prompt: str = ""
    method: str = "copy"
    start: float = field(default=0.0, metadata=OMIT_DEFAULT)
    seconds: float | None = field(default=None, metadata=OMIT_DEFAULT)


#: task kind -> its parameter class (a retarget with a baseline `method` takes BaselineParams)
TASK_PARAMS: dict[str, type[TaskParams]] = {"generate": GenerateParams, "edit": EditParams,
                                            "retarget": RetargetParams, "edit_retarget": EditRetargetParams}


def params_class(kind: str, method: str | None = None) -> type[TaskParams]:
    """The parameter class of a model task of `kind` (retarget `method` copy / copy_ik: BaselineParams)."""
    if kind == "retarget" and method not in (None, "flow"):
        return BaselineParams
    return TASK_PARAMS[kind]
