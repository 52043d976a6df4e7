"""`flowreel edit`: FlowEdit text editing (optionally retargeting at the same time)."""

from __future__ import annotations

import argparse

from flowcore.commands.common import add_model_options, load_source, progress_bar, write_outputs


def add_transport_options(p: argparse.ArgumentParser, tau_min: float) -> None:
    g = p.add_argument_group("FlowEdit")
    g.add_argument("--tau-min", type=float, default=tau_min,
                   help=f"edit strength: start time in [0, 1), smaller = stronger edit (default {tau_min})")
    g.add_argument("--n-avg", type=int, default=1, help="noise draws averaged per step")
    g.add_argument("--tail-steps", type=int, default=0, help="final target-only steps (FlowEdit n_min)")
    g.add_argument("--variant", choices=["velocity", "x1"], default="velocity",
                   help="velocity = the paper's Eq.; x1 = x1-difference variant")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("edit", help="edit a motion by changing its prompt (FlowEdit)",
                       description="Transport a source motion from its prompt to a new prompt with FlowEdit. "
                       "With --target-skeleton it also retargets (c_t = (P', S')).")
    p.add_argument("--source", required=True, help="source motion: BVH of the topology or flowreel .npz")
    p.add_argument("--source-prompt", default=None, help="prompt of the source (default: the one in its meta)")
    p.add_argument("--prompt", required=True, help="target prompt")
    p.add_argument("--target-skeleton", default=None, help="also retarget to this skeleton")
    p.add_argument("--w-src-text", type=float, default=1.5, help="source text guidance (paper 1.5)")
    p.add_argument("--w-tgt-text", type=float, default=3.5, help="target text guidance (paper 3.5)")
    p.add_argument("--w-skel", type=float, default=1.0, help="skeleton guidance, both sides (paper 1.0)")
    add_transport_options(p, 0.1)
    add_model_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from flowcore import api
    from flowcore.errors import InputError

    engine = api.Engine.load(args.checkpoint)
    src = load_source(args.source)
    src_prompt = args.source_prompt if args.source_prompt is not None else src.meta.get("prompt")
    if src_prompt is None:
        raise InputError("the source has no prompt in its meta; pass --source-prompt", args.source)
    tgt = api.resolve_skeleton(args.target_skeleton, src.skeleton) if args.target_skeleton else None
    with progress_bar("edit") as prog:
        m = api.transport(engine, src, src_prompt, args.prompt, tgt, args.tau_min, args.steps,
                          (args.w_skel, args.w_src_text), (args.w_skel, args.w_tgt_text), n_avg=args.n_avg,
                          tail_steps=args.tail_steps, seed=args.seed, variant=args.variant,
                          postprocess=args.postprocess, task="edit_retarget" if tgt else "edit", progress=prog)
    m.meta["source"] = str(args.source)
    write_outputs([m], args.out, args.order)
    return 0
