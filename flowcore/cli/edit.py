"""`flowreel edit`: FlowEdit text editing (optionally retargeting at the same time)."""

from __future__ import annotations

import argparse

from typing import Any

from flowcore.base import defaults as D
from flowcore.cli.common import (add_crop_options, set_threads, add_model_options, check_model_options, check_number,
                                      load_source, progress_bar, write_outputs, default_out, add_source_options)


def add_transport_options(p: argparse.ArgumentParser, defaults: Any) -> None:
    """FlowEdit options; `defaults` is flowcore.base.defaults.EDIT or RETARGET (the job files' values)."""
    d = defaults
    g = p.add_argument_group("FlowEdit")
    g.add_argument("--tau-min", type=float, default=d.tau_min,
                   help=f"edit strength: start time in [0, 1), smaller = stronger edit (default {d.tau_min})")
    g.add_argument("--n-avg", type=int, default=d.n_avg, help=f"noise draws averaged per step (default {d.n_avg})")
    g.add_argument("--tail-steps", type=int, default=d.tail_steps,
                   help=f"final target-only steps (FlowEdit n_min; default {d.tail_steps})")
    g.add_argument("--variant", choices=list(D.VARIANTS), default=d.variant,
                   help=f"velocity = the paper's Eq.; x1 = x1-difference variant (default {d.variant})")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("edit", help="edit a motion by changing its prompt (FlowEdit)",
                       description="Transport a source motion from its prompt to a new prompt with FlowEdit. "
                       "With --target-skeleton it also retargets (c_t = (P', S')).")
    p.add_argument("--source", required=True, help="source motion: BVH of the topology or flowreel .npz")
    p.add_argument("--source-prompt", default=None,
                   help="prompt of the source (default: the one in its meta; for a BVH or other file without one, "
                   "the empty text, i.e. the source branch is unconditioned on text)")
    p.add_argument("--prompt", required=True, help="target prompt")
    p.add_argument("--target-skeleton", default=None, help="also retarget to this skeleton")
    p.add_argument("--w-src-text", type=float, default=D.EDIT.w_src,
                   help=f"source text guidance (default {D.EDIT.w_src}, paper)")
    p.add_argument("--w-tgt-text", type=float, default=D.EDIT.w_tgt,
                   help=f"target text guidance (default {D.EDIT.w_tgt}, paper)")
    p.add_argument("--w-skel", type=float, default=None,
                   help=f"skeleton guidance, both sides (default {D.EDIT.w_skel}; {D.RETARGET.w_skel} with "
                   "--target-skeleton, as edit_retarget jobs)")
    add_transport_options(p, D.EDIT)
    add_crop_options(p)
    add_source_options(p)
    add_model_options(p, D.EDIT)
    p.set_defaults(func=run)


def check_inputs(args: argparse.Namespace) -> tuple[Any, str, Any]:
    """Everything a user can get wrong, before the model loads: option ranges, the source file
    (exists, parses, crop in range), its prompt, the target skeleton. Returns (source, its prompt,
    target skeleton or None) and fills in the --w-skel default."""
    from flowcore.model import api
    from flowcore.base.errors import InputError

    if args.w_skel is None:
        args.w_skel = D.RETARGET.w_skel if args.target_skeleton else D.EDIT.w_skel
    check_model_options(args)
    check_number("--start", args.start, lo=0.0, hi=86_400)
    check_number("--seconds", args.seconds, lo=0.0, lo_open=True, hi=86_400)
    src = load_source(args.source, start=args.start, seconds=args.seconds, up=args.up,
                      scale=args.scale)
    src_prompt = args.source_prompt if args.source_prompt is not None else src.meta.get("prompt", "")
    tgt = api.resolve_skeleton(args.target_skeleton, src.skeleton) if args.target_skeleton else None
    return src, src_prompt, tgt


def run(args: argparse.Namespace) -> int:
    from flowcore.model import api

    src, src_prompt, tgt = check_inputs(args)
    set_threads(args.threads)
    engine = api.Engine.load(args.checkpoint)
    with progress_bar("edit") as prog:
        m = api.transport(engine, src, src_prompt, args.prompt, tgt, args.tau_min, args.steps,
                          (args.w_skel, args.w_src_text), (args.w_skel, args.w_tgt_text), n_avg=args.n_avg,
                          tail_steps=args.tail_steps, seed=args.seed, variant=args.variant,
                          postprocess=args.postprocess, task="edit_retarget" if tgt else "edit", progress=prog)
    m.meta["source"] = str(args.source)
    if "crop" in src.meta:  # --start/--seconds, in seconds and frames
        m.meta["crop"] = src.meta["crop"]
    write_outputs([m], args.out or default_out("edit", args.source), args.order, render=args.render)
    return 0
