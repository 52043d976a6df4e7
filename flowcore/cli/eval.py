"""`flowreel eval`: the paper's evaluations, reproducible from a data cache (issue 6).

    flowreel eval train-evaluator --data cache/data_v1 --out runs/evaluator [--steps 1500]
    flowreel eval generation --checkpoint CK [--ablation CK2] --evaluator runs/evaluator --data cache/data_v1 \\
                             --out runs/eval [--limit N] [--repeats 20] [--solver euler --steps 20]
    flowreel eval retarget   --checkpoint CK --out runs/eval [--data-root ../shared/data --pairs 200 --val-pairs 30]
    flowreel eval retarget   --protocol cache --checkpoint CK --data cache/data_v1 --out runs/eval [--limit 40]
    flowreel eval edit       --checkpoint CK --evaluator runs/evaluator --data cache/data_v1 --out runs/eval [--limit 32]
    flowreel eval judge      [--checkpoint CK] --data cache/data_v2 --out runs/eval [--limit N] [--seeds 2]

Each writes <out>/<name>.json (every number and setting) and <out>/<name>.md (the table); `edit`
also writes <out>/edit_tradeoff.png. Without --checkpoint the shipped default model is used.
Protocols are documented in docs/RESULTS.md (with the commands behind the published tables) and
flowcore/evaluation/evaluator.py; the code is in flowcore/evaluation/generation.py, retargeting.py and editing.py.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

from flowcore.base import defaults as D
from flowcore.cli.common import HEADING_HELP
from flowcore.cli.common import seed_value as _seed
from flowcore.evaluation.settings import (
    EDIT_TAUS,
    RETARGET_TAUS,
    RETARGET_TEXTS,
    USER_RETARGET_TAUS,
    EditSettings,
    GenerationSettings,
    RetargetSettings,
    UserRetargetSettings,
)

HELP = "evaluation: train the retrieval evaluator; generation, retargeting and editing metrics; independent judge"
# the flags' defaults are the settings' (flowcore.evaluation.settings, torch-free)
G, U, R, E = GenerationSettings, UserRetargetSettings, RetargetSettings, EditSettings


def _floats(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a comma list of numbers, got {text!r}") from None


def _csv_floats(xs: tuple[float, ...]) -> str:
    return ",".join(f"{x:g}" for x in xs)


def _csv(text: str) -> tuple[str, ...]:
    return tuple(t.strip() for t in text.split(",") if t.strip())


def _common(p: argparse.ArgumentParser, out_default: str = "runs/eval", data_required: bool = True) -> None:
    p.add_argument("--data", required=data_required, default=None, metavar="DIR",
                   help="data cache (flowreel data build)" + ("" if data_required else "; --protocol cache only"))
    p.add_argument("--out", default=out_default, metavar="DIR", help=f"output folder (default {out_default})")
    p.add_argument("--seed", type=_seed, default=0, help="seed of every random choice (default 0)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("eval", help=HELP, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="eval_command", metavar="SUBCOMMAND")

    t = sub.add_parser("train-evaluator", help="train the TMR-style text-motion retrieval evaluator on the train split",
                       description="Contrastive (InfoNCE) text-motion model over x_gen features and frozen MiniLM "
                       "sentence embeddings; writes evaluator.safetensors + evaluator.json (+ evaluator.md). "
                       "Defaults take ~10 minutes on 2 CPU cores for the full cache.")
    _common(t, "runs/evaluator")
    t.add_argument("--steps", type=int, default=1500, help="optimizer steps (default 1500)")
    t.add_argument("--batch-size", type=int, default=64, help="contrastive batch (default 64)")
    t.add_argument("--lr", type=float, default=5e-4, help="peak learning rate (default 5e-4, cosine)")
    t.add_argument("--window", type=int, default=None, help="training crop in frames (default: the cache's window)")
    t.add_argument("--sources", type=_csv, default=None, help="comma list of sources to train on (default all)")
    t.add_argument("--d-model", type=int, default=None, help="encoder width (default 128)")
    t.add_argument("--layers", type=int, default=None, help="encoder layers (default 3)")
    t.set_defaults(func=run_train_evaluator)

    g = sub.add_parser("generation", help="paper Table gen: R-Precision, FID, diversity, multimodality, CLIP-score",
                       description="Generate the prompts of the held-out clips and score them with the evaluator. "
                       f"Default sampling: `flowreel generate`'s ({D.GENERATE.solver} x {D.GENERATE.steps}), batches "
                       "of 16; the full test split (394 clips + 64 for multimodality) takes a few minutes per "
                       "checkpoint on 2 idle cores; --limit N keeps a run short.")
    _common(g)
    g.add_argument("--checkpoint", default=None, help="the model (default: the shipped default model)")
    g.add_argument("--label", default="ours", help="row label of --checkpoint (default 'ours')")
    g.add_argument("--ablation", default=None, help="a second checkpoint, e.g. the no-joint-attention ablation")
    g.add_argument("--ablation-label", default="ours without joint attention", help="row label of --ablation")
    g.add_argument("--evaluator", required=True, help="evaluator directory (flowreel eval train-evaluator)")
    g.add_argument("--split", default="test", help="split to evaluate on (default test)")
    g.add_argument("--sources", type=_csv, default=None, help="comma list of sources (default all)")
    g.add_argument("--limit", type=int, default=None, help="at most N clips (deterministic subset)")
    g.add_argument("--repeats", type=int, default=G.repeats,
                   help=f"metric draws for the 95%% CIs (default {G.repeats})")
    g.add_argument("--gen-repeats", type=int, default=G.gen_repeats,
                   help=f"independent generation runs (default {G.gen_repeats})")
    g.add_argument("--solver", default=D.GENERATE.solver, choices=list(D.SOLVERS),
                   help=f"ODE solver (default {D.GENERATE.solver}, as `flowreel generate`)")
    g.add_argument("--steps", type=int, default=D.GENERATE.steps,
                   help=f"solver steps (default {D.GENERATE.steps}, as `flowreel generate`; paper: rk4 x 100)")
    g.add_argument("--w-text", type=float, default=D.GENERATE.w_text, help=f"text guidance (default {D.GENERATE.w_text}, paper)")
    g.add_argument("--w-skel", type=float, default=D.GENERATE.w_skel, help=f"skeleton guidance (default {D.GENERATE.w_skel}, paper)")
    g.add_argument("--batch", type=int, default=G.batch, help=f"clips per sampling batch (default {G.batch})")
    g.add_argument("--mm-prompts", type=int, default=G.mm_prompts,
                   help=f"prompts for multimodality (default {G.mm_prompts})")
    g.add_argument("--mm-samples", type=int, default=G.mm_samples,
                   help=f"generations per multimodality prompt (default {G.mm_samples})")
    g.add_argument("--frames", type=int, default=None, help="feature frames per clip (default: the model window)")
    g.add_argument("--embed-from", default=G.embed_from, choices=("fk", "gen"),
                   help="embed motions as rendered (fk: FK decode re-encoded, default) or the raw x_gen output")
    g.add_argument("--heading", choices=list(D.HEADINGS), default=D.GENERATE.heading,
                   help=f"{HEADING_HELP} (default {D.GENERATE.heading})")
    g.add_argument("--no-nn", action="store_true", help="skip the nearest-neighbour retrieval baseline")
    g.set_defaults(func=run_generation)

    j = sub.add_parser("judge", help="independent judge: interpretable features + classifiers fitted on real takes",
                       description="A second judge of text-to-motion beside the learned evaluator (issue 12; "
                       "flowcore/evaluation/judge.py): 46 hand-made features of world-frame joint positions (speeds, heights, "
                       "lean, steps, turning, arm use, asymmetry, jerk), kNN and logistic classifiers of Bandai-2 "
                       "content and style fitted ONLY on the real train-split takes of --data. Scores real held-out "
                       "takes, our generations (api.generate at `flowreel generate`'s defaults, one clip per "
                       "content x style label, the label's canonical phrasing) and nearest-neighbour retrieval of "
                       "training clips: accuracy overall and per content, a turn-angle table for the turn prompts, "
                       "and plausibility (foot skate, lowest foot joint and frames below the real floor y = 0, "
                       "joint acceleration). Writes <out>/judge.json + judge.md; generated positions are kept in "
                       "<out>/judge_generated.npz and reused by a rerun with the same checkpoint and settings. "
                       "At `flowreel generate`'s defaults the 70 clips take a few minutes on 2 CPU cores.")
    _common(j, "runs/eval")
    j.add_argument("--checkpoint", default=None, help="the model (default: the shipped default model)")
    j.add_argument("--seconds", type=float, default=D.GENERATE.seconds,
                   help=f"generated length (default {D.GENERATE.seconds:g}, `flowreel generate`'s)")
    j.add_argument("--solver", choices=list(D.SOLVERS), default=D.GENERATE.solver,
                   help=f"ODE solver (default {D.GENERATE.solver})")
    j.add_argument("--steps", type=int, default=D.GENERATE.steps, help=f"solver steps (default {D.GENERATE.steps})")
    j.add_argument("--w-text", type=float, default=D.GENERATE.w_text,
                   help=f"text guidance (default {D.GENERATE.w_text})")
    j.add_argument("--w-skel", type=float, default=D.GENERATE.w_skel,
                   help=f"skeleton guidance (default {D.GENERATE.w_skel})")
    j.add_argument("--no-postprocess", dest="postprocess", action="store_false", default=D.GENERATE.postprocess,
                   help="score the raw model output (default: post-processed, as `flowreel generate`)")
    j.add_argument("--heading", choices=list(D.HEADINGS), default=D.GENERATE.heading,
                   help=f"{HEADING_HELP} (default {D.GENERATE.heading})")
    j.add_argument("--seeds", type=int, default=1,
                   help="generations per label, seeds --seed, --seed + 1, ... (default 1)")
    j.add_argument("--limit", type=int, default=None, help="at most N labels (deterministic subset; default all 70)")
    j.add_argument("--no-nn", action="store_true", help="skip the nearest-neighbour retrieval row")
    j.add_argument("--no-loo", action="store_true", help="skip the leave-one-out / cross-validation ceiling")
    j.add_argument("--contents", default=None, metavar="LIST",
                   help="only these contents (comma list of prompts/bandai.yaml content names; default all)")
    j.add_argument("--styles", default=None, metavar="LIST",
                   help="only these styles (comma list; default all)")
    j.add_argument("--phrasing", choices=["canonical", "heldout"], default="canonical",
                   help="prompt per label: its canonical training phrasing (default) or one held out of training")
    j.set_defaults(func=run_judge)

    r = sub.add_parser("retarget", help="paper Table retargeting on Mixamo pairs, scored as a user sees the output",
                       description="--protocol user (default): ground-truth pairs straight from the Mixamo BVH files "
                       "(whole clips, 60 fps, world frame, real floor), Copy, Copy + IK and Copy + floor on all test pairs, ours "
                       "(api.retarget as a user calls it, + post-processing) on a stratified subset with tau_min "
                       "chosen on validation pairs; only the first-frame root x/z is aligned (no re-flooring, no "
                       "canonicalisation). Writes retarget.json (every pair) + retarget.md. The baselines on all "
                       "703 test pairs take about 2 minutes on 2 cores; ours costs model time per pair (printed). "
                       "--protocol cache: the older protocol on the data cache (first 120 frames at 30 fps, each "
                       "motion on its own floor, canonical frames; unseen presets); writes retarget_cache.*.")
    _common(r, data_required=False)
    r.add_argument("--protocol", choices=("user", "cache"), default="user",
                   help="user: BVH pairs scored as delivered (default); cache: the old cache protocol")
    r.add_argument("--data-root", default=None, metavar="DIR",
                   help="mocap root with mixamo/ (user protocol; default $FLOWREEL_DATA_ROOT or ../shared/data)")
    r.add_argument("--checkpoint", default=None, help="the model (default: the shipped default model)")
    r.add_argument("--split", default="test", help="target split (default test)")
    r.add_argument("--val-split", default="val", help="split whose pairs choose tau_min (default val)")
    r.add_argument("--pairs", type=int, default=U.pairs,
                   help=f"user: test pairs for ours, a stratified hash subset (default {U.pairs}; 0 = all)")
    r.add_argument("--baseline-pairs", type=int, default=0,
                   help="user: test pairs for Copy / Copy + IK (default 0 = all); ours' pairs are always included")
    r.add_argument("--val-pairs", type=int, default=U.val_pairs,
                   help=f"user: validation pairs of the tau_min sweep (default {U.val_pairs})")
    r.add_argument("--max-seconds", type=float, default=None,
                   help="user: run ours only on pairs up to this length (development; default all)")
    r.add_argument("--no-ours", action="store_true", help="user: baselines only (no model)")
    r.add_argument("--no-post", action="store_true", help="user: do not score ours + post-processing")
    r.add_argument("--n-avg", type=int, default=U.n_avg,
                   help=f"user: noise draws averaged per FlowEdit step (default {U.n_avg}, `flowreel retarget`'s)")
    r.add_argument("--text", choices=list(RETARGET_TEXTS), default=U.text,
                   help="user: text on both FlowEdit branches (paper C0 / C1 / C2): none (empty, the default), "
                        "caption (the motion's own), counterfactual (a length-matched caption of another motion)")
    r.add_argument("--w-text", type=float, default=U.w_text,
                   help=f"user: text guidance with --text caption / counterfactual (default {U.w_text:g}; the "
                        "paper's calibrated term: 0.25)")
    r.add_argument("--floor", action=argparse.BooleanOptionalAction, default=U.floor,
                   help=f"user: ours keeps the source's foot heights over the floor, as `flowreel retarget` does "
                   f"(default {U.floor}; --no-floor scores the model's own root height)")
    r.add_argument("--worst", type=int, default=U.worst,
                   help=f"user: worst pairs listed per method (default {U.worst})")
    r.add_argument("--limit", type=int, default=R.limit, help=f"cache: test pairs (default {R.limit}; 0 = all)")
    r.add_argument("--val-limit", type=int, default=R.val_limit,
                   help=f"cache: validation pairs (default {R.val_limit}; 0 = all)")
    r.add_argument("--taus", type=_floats, default=None,
                   help=f"start steps tau_min to sweep (user default {_csv_floats(USER_RETARGET_TAUS)} on the val "
                   f"pairs; cache default {_csv_floats(RETARGET_TAUS)})")
    r.add_argument("--steps", type=int, default=None,
                   help="FlowEdit steps (user default: `flowreel retarget`'s, flowcore.base.defaults.RETARGET.steps; "
                   f"cache: Euler steps of the [0,1] grid, default {R.steps})")
    r.add_argument("--w-skel", type=float, default=U.w_skel,
                   help=f"skeleton guidance, both sides (default {U.w_skel:g}, paper and `flowreel retarget`)")
    r.add_argument("--batch", type=int, default=R.batch, help=f"cache: pairs per batch (default {R.batch})")
    r.add_argument("--presets", type=_csv, default=None,
                   help="cache: unseen skeleton presets (comma list; empty string = none; default: every "
                        "preset of flowcore/motion/topologies/presets.yaml)")
    r.add_argument("--preset-sources", type=int, default=R.preset_sources,
                   help=f"cache: source clips for the preset targets (default {R.preset_sources})")
    r.add_argument("--frames", type=int, default=None, help="cache: feature frames per pair (default: the model window)")
    r.set_defaults(func=run_retarget)

    e = sub.add_parser("edit", help="editing proxies: edit accuracy vs source preservation, with baselines",
                       description="Style and hand edits of Bandai clips: FlowEdit over a tau_min sweep, regeneration "
                       "from scratch, MDM-style mask inpainting; writes edit.json, edit.md and edit_tradeoff.png. The defaults "
                       "(32 edits) take about 5 minutes for the default model on 2 idle cores.")
    _common(e)
    e.add_argument("--checkpoint", default=None, help="the model (default: the shipped default model)")
    e.add_argument("--evaluator", required=True, help="evaluator directory")
    e.add_argument("--split", default="test", help="split of the source clips (default test)")
    e.add_argument("--limit", type=int, default=E.limit, help=f"edits (default {E.limit}; 0 = all)")
    e.add_argument("--taus", type=_floats, default=EDIT_TAUS,
                   help=f"FlowEdit tau_min sweep (default {_csv_floats(EDIT_TAUS)})")
    e.add_argument("--steps", type=int, default=E.steps,
                   help=f"FlowEdit grid steps over [0,1] (default {E.steps}; paper 100)")
    e.add_argument("--gen-steps", type=int, default=E.gen_steps,
                   help=f"Euler steps of the baselines (default {E.gen_steps})")
    e.add_argument("--families", type=_csv, default=E.families,
                   help=f"edit families (default {','.join(E.families)})")
    e.add_argument("--batch", type=int, default=E.batch, help=f"edits per batch (default {E.batch})")
    e.add_argument("--frames", type=int, default=None, help="feature frames per clip (default: the model window)")
    e.add_argument("--embed-from", default=E.embed_from, choices=("fk", "gen"),
                   help="embed motions as rendered (fk, default) or the raw x_gen output")
    e.set_defaults(func=run_edit)
    p.set_defaults(func=lambda args: (p.print_help(), 1)[1])


# ----------------------------------------------------------------------------- helpers


def _setup(args: argparse.Namespace) -> None:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
    import torch

    if args.threads:
        torch.set_num_threads(int(args.threads))


def _machine() -> dict[str, Any]:
    return {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count(),
            "processor": platform.processor() or platform.machine()}


def _write(path: Path, text: str) -> None:
    from flowcore.base.atomic import atomic_write_text

    atomic_write_text(path, text)


def _json_safe(obj: Any) -> Any:
    """NaN/inf -> None (strict JSON), tuples -> lists, recursively."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    return obj


def _finish(args: argparse.Namespace, name: str, result: dict[str, Any], markdown: str, t0: float) -> int:
    out = Path(args.out)
    result = dict(result)
    result["command"] = "flowreel " + " ".join(sys.argv[1:]) if sys.argv and "flowreel" in sys.argv[0] else None
    result["argv"] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(args).items() if k != "func"}
    result["machine"] = _machine()
    result["total_wall_s"] = round(time.time() - t0, 1)
    from flowcore.base.atomic import atomic_write_json

    atomic_write_json(out / f"{name}.json", _json_safe(result))
    header = f"# {name} evaluation\n\n"
    footer = f"\nWall time {result['total_wall_s']} s; machine: {result['machine']['processor']}, " \
             f"{result['machine']['cpus']} CPUs.\n"
    _write(out / f"{name}.md", header + markdown + footer)
    print(markdown)
    print(out / f"{name}.json")
    print(out / f"{name}.md")
    return 0


def _limit(v: int | None) -> int | None:
    return None if v is None or v <= 0 else int(v)


# ----------------------------------------------------------------------------- commands


def run_train_evaluator(args: argparse.Namespace) -> int:
    _setup(args)
    from flowcore.evaluation.evaluator import (
        EvaluatorTraining,
        evaluator_markdown,
        train_evaluator,
    )

    t0 = time.time()
    tr = EvaluatorTraining(steps=args.steps, batch_size=args.batch_size, lr=args.lr, window=args.window,
                           sources=list(args.sources) if args.sources else None, seed=args.seed)
    cfg = {k: v for k, v in (("d_model", args.d_model), ("n_layers", args.layers)) if v}
    ev = train_evaluator(args.data, args.out, tr, config=cfg, progress=not args.quiet)
    md = evaluator_markdown(ev)
    _write(Path(args.out) / "evaluator.md", md + f"\nWall time {time.time() - t0:.1f} s.\n")
    print(md)
    print(Path(args.out) / "evaluator.json")
    return 0


def run_generation(args: argparse.Namespace) -> int:
    _setup(args)
    from flowcore.evaluation.generation import evaluate_generation, generation_markdown

    t0 = time.time()
    s = GenerationSettings(solver=args.solver, steps=args.steps, w_text=args.w_text, w_skel=args.w_skel,
                           batch=args.batch, repeats=args.repeats, gen_repeats=args.gen_repeats,
                           mm_prompts=args.mm_prompts, mm_samples=args.mm_samples, seed=args.seed,
                           embed_from=args.embed_from, heading=args.heading, frames=args.frames)
    cks = [(args.label, args.checkpoint)] + ([(args.ablation_label, args.ablation)] if args.ablation else [])
    res = evaluate_generation(args.evaluator, args.data, cks, s, split=args.split, sources=args.sources,
                              limit=_limit(args.limit), nn_baseline=not args.no_nn, progress=not args.quiet)
    return _finish(args, "generation", res, generation_markdown(res), t0)


def _names(text: str | None) -> tuple[str, ...] | None:
    return tuple(x.strip() for x in text.split(",") if x.strip()) or None if text else None


def run_judge(args: argparse.Namespace) -> int:
    _setup(args)
    from flowcore.evaluation.judge import JudgeSettings, evaluate_judge, judge_markdown

    t0 = time.time()
    s = JudgeSettings(seconds=args.seconds, solver=args.solver, steps=args.steps, w_text=args.w_text,
                      w_skel=args.w_skel, postprocess=args.postprocess, heading=args.heading,
                      seeds=max(1, args.seeds), seed=args.seed,
                      limit=_limit(args.limit), nn=not args.no_nn, loo=not args.no_loo,
                      contents=_names(args.contents), styles=_names(args.styles), phrasing=args.phrasing)
    res = evaluate_judge(args.data, args.checkpoint, s, out_dir=args.out, progress=not args.quiet)
    return _finish(args, "judge", res, judge_markdown(res), t0)


def _data_root(arg: str | None) -> Path:
    """--data-root, else $FLOWREEL_DATA_ROOT, else ../shared/data (the project's layout)."""
    from flowcore.base.errors import InputError

    p = Path(arg or os.environ.get("FLOWREEL_DATA_ROOT") or "../shared/data")
    if not (p / "mixamo").is_dir():
        raise InputError("no mixamo/ folder under the data root; pass --data-root DIR", p)
    return p


def run_retarget(args: argparse.Namespace) -> int:
    _setup(args)
    return run_retarget_user(args) if args.protocol == "user" else run_retarget_cache(args)


def run_retarget_user(args: argparse.Namespace) -> int:
    from flowcore.evaluation.retargeting import evaluate_retarget_user, retarget_user_markdown

    t0 = time.time()
    s = UserRetargetSettings(pairs=_limit(args.pairs), baseline_pairs=_limit(args.baseline_pairs),
                             val_pairs=_limit(args.val_pairs), taus=tuple(args.taus or USER_RETARGET_TAUS),
                             steps=args.steps or U.steps, w_skel=args.w_skel, floor=args.floor, seed=args.seed,
                             n_avg=args.n_avg, text=args.text, w_text=args.w_text,
                             ours=not args.no_ours,
                             post=not args.no_post, max_seconds=args.max_seconds, worst=args.worst)
    res = evaluate_retarget_user(_data_root(args.data_root), args.checkpoint, s, split=args.split,
                                 val_split=args.val_split, progress=not args.quiet)
    for m, c in res["cost"].items():
        print(f"cost {m}: {c['s_per_pair']:.3g} s per pair, {c['s_per_motion_s']:.3g} s per second of motion "
              f"({c['pairs']} pairs)", file=sys.stderr)
    return _finish(args, "retarget", res, retarget_user_markdown(res), t0)


def run_retarget_cache(args: argparse.Namespace) -> int:
    from flowcore.base.errors import InputError
    from flowcore.evaluation.retargeting import evaluate_retarget, retarget_markdown

    if not args.data:
        raise InputError("--protocol cache needs --data (a data cache from `flowreel data build`)")
    t0 = time.time()
    s = RetargetSettings(taus=tuple(args.taus or RETARGET_TAUS), steps=args.steps or R.steps, w_skel=args.w_skel,
                         batch=args.batch, limit=_limit(args.limit), val_limit=_limit(args.val_limit),
                         presets=None if args.presets is None else tuple(args.presets), preset_sources=args.preset_sources, frames=args.frames,
                         seed=args.seed)
    res = evaluate_retarget(args.data, args.checkpoint, s, split=args.split, val_split=args.val_split,
                            progress=not args.quiet)
    res["protocol"] = "cache (old protocol: own floor, canonical)"
    return _finish(args, "retarget_cache", res, retarget_markdown(res), t0)


def run_edit(args: argparse.Namespace) -> int:
    _setup(args)
    from flowcore.evaluation.editing import edit_markdown, evaluate_edit, plot_edit_tradeoff

    t0 = time.time()
    s = EditSettings(taus=tuple(args.taus), steps=args.steps, gen_steps=args.gen_steps, batch=args.batch,
                     limit=_limit(args.limit), families=tuple(args.families), embed_from=args.embed_from,
                     frames=args.frames, seed=args.seed)
    res = evaluate_edit(args.evaluator, args.data, args.checkpoint, s, split=args.split, progress=not args.quiet)
    png = plot_edit_tradeoff(res, Path(args.out) / "edit_tradeoff.png")
    res["plot"] = str(png)
    return _finish(args, "edit", res, edit_markdown(res, png.name), t0)
