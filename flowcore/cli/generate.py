"""`flowreel generate`: text-to-motion on any skeleton of the model's topology."""

from __future__ import annotations

import argparse

from flowcore.base import defaults as D
from flowcore.cli.common import (HEADING_HELP, add_model_options, check_model_options, check_number, default_out,
                                 progress_bar, set_threads, write_outputs)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("generate", help="generate motion from a text prompt",
                       description="Generate motion from a prompt on a skeleton (preset, T-pose BVH or character folder).")
    p.add_argument("--prompt", required=True, help='e.g. "a person walks forward happily"')
    p.add_argument("--frames", type=int, default=None,
                   help=f"number of frames (default: {D.GENERATE.seconds:g} s at the model fps)")
    p.add_argument("--seconds", type=float, default=None, help="length in seconds (alternative to --frames)")
    p.add_argument("--skeleton", default="default", help="preset name, T-pose BVH file or Mixamo character folder")
    p.add_argument("--samples", type=int, default=1, help="number of samples (one batch; default 1)")
    p.add_argument("--solver", choices=list(D.SOLVERS), default=D.GENERATE.solver,
                   help=f"ODE solver (default {D.GENERATE.solver})")
    p.add_argument("--w-text", type=float, default=D.GENERATE.w_text,
                   help=f"text guidance weight (default {D.GENERATE.w_text}, paper)")
    p.add_argument("--w-skel", type=float, default=D.GENERATE.w_skel,
                   help=f"skeleton guidance weight (default {D.GENERATE.w_skel}, paper)")
    p.add_argument("--heading", choices=list(D.HEADINGS), default=D.GENERATE.heading,
                   help=f"{HEADING_HELP} (default {D.GENERATE.heading})")
    add_model_options(p, D.GENERATE)
    p.set_defaults(func=run)


def check_inputs(args: argparse.Namespace) -> None:
    """Option ranges and the skeleton name (presets are applied to the checkpoint's skeleton after
    loading; files and folders are read now), before the model loads. Imports no torch."""
    from flowcore.model import api
    from flowcore.base.errors import InputError
    from flowcore.motion.presets import list_presets

    check_model_options(args)
    if args.frames is not None and args.seconds is not None:
        raise InputError("give either --frames or --seconds, not both")
    check_number("--frames", args.frames, lo=2, hi=100_000)  # the job schema's bounds
    check_number("--seconds", args.seconds, lo=0.0, lo_open=True, hi=3600)
    check_number("--samples", args.samples, lo=1, hi=1000)
    if args.skeleton not in ("", "default") and args.skeleton not in list_presets():
        api.resolve_skeleton(args.skeleton, None)  # a T-pose file or character folder, else the error listing choices


def run(args: argparse.Namespace) -> int:
    from flowcore.model import api

    check_inputs(args)
    set_threads(args.threads)
    engine = api.Engine.load(args.checkpoint)
    skel = api.resolve_skeleton(args.skeleton, engine.skeleton)
    with progress_bar("generate") as prog:
        motions = api.generate(engine, args.prompt, skel, frames=args.frames,
                               seconds=D.GENERATE.seconds if args.frames is None and args.seconds is None else args.seconds,
                               samples=args.samples, seed=args.seed, solver=args.solver, steps=args.steps,
                               w_text=args.w_text, w_skel=args.w_skel, postprocess=args.postprocess, progress=prog,
                               heading=args.heading)
    write_outputs(motions, args.out or default_out("generate", args.prompt), args.order, render=args.render)
    return 0
