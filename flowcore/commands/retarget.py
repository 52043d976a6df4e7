"""`flowreel retarget`: intra-structural retargeting with FlowEdit (skeleton condition changed)."""

from __future__ import annotations

import argparse

from flowcore.commands.common import add_model_options, load_source, progress_bar, write_outputs
from flowcore.commands.edit import add_transport_options


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("retarget", help="retarget a motion to another skeleton of the topology (FlowEdit)",
                       description="c_s = (null, S) -> c_t = (null, S'). The output is the predicted rotations "
                       "applied to the fixed target skeleton by FK (paper).")
    p.add_argument("--source", required=True, help="source motion: BVH of the topology or flowreel .npz")
    p.add_argument("--target-skeleton", required=True, help="preset name, T-pose BVH file or Mixamo character folder")
    p.add_argument("--w-skel", type=float, default=0.8, help="skeleton guidance, both sides (paper 0.8)")
    add_transport_options(p, 0.2)
    add_model_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from flowcore import api

    engine = api.Engine.load(args.checkpoint)
    src = load_source(args.source)
    tgt = api.resolve_skeleton(args.target_skeleton, src.skeleton)
    with progress_bar("retarget") as prog:
        m = api.retarget(engine, src, tgt, tau_min=args.tau_min, steps=args.steps, w_skel=args.w_skel,
                         n_avg=args.n_avg, tail_steps=args.tail_steps, seed=args.seed, variant=args.variant,
                         postprocess=args.postprocess, progress=prog)
    m.meta["source"] = str(args.source)
    write_outputs([m], args.out, args.order)
    return 0
