"""`flowreel retarget`: intra-structural retargeting with FlowEdit (skeleton condition changed)."""

from __future__ import annotations

import argparse

from typing import Any

from flowcore.base import defaults as D
from flowcore.cli.common import (add_crop_options, set_threads, add_model_options, check_model_options, check_number,
                                      load_source, progress_bar, write_outputs, default_out, add_source_options)
from flowcore.cli.edit import add_transport_options


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("retarget", help="retarget a motion to another skeleton of the topology (FlowEdit)",
                       description="c_s = (null, S) -> c_t = (null, S'). The output is the predicted rotations "
                       "applied to the fixed target skeleton by FK (paper), in the source's world (it starts "
                       "where the source starts, faces where it faces, and travels its path scaled by the "
                       "hip-height ratio, as Copy does), with the source's frame count and fps, for a source "
                       "of any length (overlapping 4-s windows).")
    p.add_argument("--source", required=True, help="source motion: BVH of the topology or flowreel .npz")
    p.add_argument("--target-skeleton", required=True, help="preset name, T-pose BVH file or Mixamo character folder")
    p.add_argument("--method", choices=list(D.RETARGET_METHODS), default=D.RETARGET.method,
                   help=f"flow = the model (FlowEdit); copy = the source's rotations on the target, root scaled "
                   f"by hip height; copy_ik = copy + foot locking/leg IK/smoothing; copy_floor = copy with the feet "
                   f"kept at the source's height over the floor. The baselines load no model and ignore the "
                   f"sampling options (default {D.RETARGET.method})")
    p.add_argument("--floor", action=argparse.BooleanOptionalAction, default=D.RETARGET.floor,
                   help="flow: correct the root height so that the feet keep the source's height over the "
                   "floor on its contact frames (times the hip-height ratio), as Mixamo's retargeter does; "
                   f"--no-floor keeps the model's own root height (default {D.RETARGET.floor})")
    p.add_argument("--w-skel", type=float, default=D.RETARGET.w_skel,
                   help=f"skeleton guidance, both sides (default {D.RETARGET.w_skel}, paper)")
    add_transport_options(p, D.RETARGET)
    add_crop_options(p)
    add_source_options(p)
    add_model_options(p, D.RETARGET)
    p.set_defaults(func=run)


def check_inputs(args: argparse.Namespace) -> tuple[Any, Any]:
    """Everything a user can get wrong, before any model loads: option ranges, the source file
    (exists, parses, crop in range) and the target skeleton. Returns (source, target skeleton)."""
    from flowcore.model import api

    check_model_options(args)
    check_number("--start", args.start, lo=0.0, hi=86_400)
    check_number("--seconds", args.seconds, lo=0.0, lo_open=True, hi=86_400)
    src = load_source(args.source, start=args.start, seconds=args.seconds, up=args.up,
                      scale=args.scale)
    return src, api.resolve_skeleton(args.target_skeleton, src.skeleton)


def run(args: argparse.Namespace) -> int:
    from flowcore.model import api

    src, tgt = check_inputs(args)
    if args.method != "flow":  # a baseline: the model is never loaded
        from flowcore.motion.retarget_methods import baseline_retarget

        m = baseline_retarget(args.method, src, tgt)
    else:
        set_threads(args.threads)
        engine = api.Engine.load(args.checkpoint)
        with progress_bar("retarget") as prog:
            m = api.retarget(engine, src, tgt, tau_min=args.tau_min, steps=args.steps, w_skel=args.w_skel,
                             n_avg=args.n_avg, tail_steps=args.tail_steps, seed=args.seed, variant=args.variant,
                             postprocess=args.postprocess, progress=prog, floor=args.floor)
    m.meta["source"] = str(args.source)
    m.meta["method"] = args.method
    if "crop" in src.meta:  # --start/--seconds, in seconds and frames
        m.meta["crop"] = src.meta["crop"]
    write_outputs([m], args.out or default_out("retarget", args.source), args.order, render=args.render)
    return 0
