"""The settings of the three evaluations and their sweeps: `GenerationSettings`,
`UserRetargetSettings` (the default retargeting protocol), `RetargetSettings` (the old cache
protocol) and `EditSettings`. Every field changes a number and is recorded in a result's `settings`.

Torch-free on purpose: `flowreel eval` (flowcore.cli.eval) takes its argparse defaults from here
while it builds `--help`. The evaluations (flowcore.evaluation.generation, .retargeting, .editing)
re-export the names they use. Protocols: docs/RESULTS.md.
"""

from __future__ import annotations

import dataclasses

from flowcore.base import defaults as _defaults
from flowcore.base.defaults import EDIT

# ============================================================================== generation


@dataclasses.dataclass
class GenerationSettings:
    """Sampling and metric settings of `evaluate_generation`."""

    solver: str = _defaults.GENERATE.solver  # what `flowreel generate` uses (flowcore.base.defaults.GENERATE)
    steps: int = _defaults.GENERATE.steps
    w_text: float = _defaults.GENERATE.w_text
    w_skel: float = _defaults.GENERATE.w_skel
    batch: int = 16
    repeats: int = 20
    gen_repeats: int = 1
    mm_prompts: int = 16
    mm_samples: int = 4
    r_batch: int = 32
    div_pairs: int = 300
    mm_pairs: int = 10
    seed: int = 0
    embed_from: str = "fk"
    heading: str = _defaults.GENERATE.heading  # where the FK decode takes the facing from
    frames: int | None = None  # feature frames per clip (default: min of the models' windows)


# ============================================================================== retargeting

RETARGET_TAUS = (0.05, 0.10, 0.20, 0.30, 0.40)
USER_RETARGET_TAUS = (0.5, 0.7, 0.8, 0.9)
RETARGET_TEXTS = ("none", "caption", "counterfactual")  # UserRetargetSettings.text
RETARGET_DEFAULTS = _defaults.RETARGET  # the user's defaults (steps, w_skel, postprocess)


@dataclasses.dataclass
class UserRetargetSettings:
    """Sizes and model settings of `evaluate_retarget_user` (every field is recorded in the result)."""

    pairs: int | None = 200  # test pairs for ours (stratified hash subset); None = all
    baseline_pairs: int | None = None  # test pairs for the baselines (stratified subset); None = all
    val_pairs: int | None = 30  # validation pairs of the tau_min sweep (hash order); None = all
    taus: tuple[float, ...] = USER_RETARGET_TAUS  # tau_min candidates, chosen on val (lowest mean FK MSE)
    steps: int = RETARGET_DEFAULTS.steps  # what `flowreel retarget` uses (flowcore.base.defaults.RETARGET)
    w_skel: float = RETARGET_DEFAULTS.w_skel
    floor: bool = RETARGET_DEFAULTS.floor  # ours: the feet keep the source's height over the floor
    n_avg: int = RETARGET_DEFAULTS.n_avg  # noise draws averaged per FlowEdit step
    # the text on both branches (paper C0 / C1 / C2): none = empty (the default), caption = the
    # motion's own caption, counterfactual = a length-matched caption of another Mixamo motion
    # (flowcore.evaluation.retargeting.retarget_text); weighted by w_text
    text: str = "none"
    w_text: float = RETARGET_DEFAULTS.w_text
    seed: int = 0
    ours: bool = True  # False: baselines only (no model needed)
    post: bool = True  # also score ours + post-processing (flowcore.motion.postprocess, = api's postprocess=True)
    max_seconds: float | None = None  # ours only on pairs up to this length (development); None = all
    old_protocol: bool = True  # secondary column: cache protocol MSE of the same outputs
    worst: int = 10  # worst pairs listed per method


@dataclasses.dataclass
class RetargetSettings:
    """Sweep, sizes and model settings of `evaluate_retarget` (the old cache protocol)."""

    taus: tuple[float, ...] = RETARGET_TAUS
    steps: int = 40  # Euler steps of the full [0, 1] grid; a start at tau integrates round((1 - tau) * steps)
    w_skel: float = 0.8
    batch: int = 8
    limit: int | None = 40  # test pairs
    val_limit: int | None = 20  # validation pairs (choose tau)
    presets: tuple[str, ...] | None = None  # None: every preset of flowcore/motion/topologies/presets.yaml
    preset_sources: int = 6
    default_tau: float = 0.2  # used when there are no validation pairs
    frames: int | None = None
    seed: int = 0


# ============================================================================== editing

EDIT_TAUS = (0.05, 0.10, 0.20, 0.35, 0.50)


@dataclasses.dataclass
class EditSettings:
    """Sweep, baselines and sizes of `evaluate_edit`."""

    taus: tuple[float, ...] = EDIT_TAUS
    steps: int = 40  # FlowEdit grid over [0, 1]; a start at tau integrates round((1 - tau) * steps) steps
    w_src: tuple[float, float] = (EDIT.w_skel, EDIT.w_src)  # (w_skel, w_text), paper (flowcore.base.defaults)
    w_tgt: tuple[float, float] = (EDIT.w_skel, EDIT.w_tgt)
    gen_solver: str = "euler"  # regeneration / inpainting baselines
    gen_steps: int = 20
    w_text: float = 2.0
    w_skel: float = 1.0
    batch: int = 8
    limit: int | None = 32
    families: tuple[str, ...] = ("style", "hand")
    embed_from: str = "fk"
    frames: int | None = None
    seed: int = 0
