"""`flowreel generate`: text-to-motion on any skeleton of the model's topology."""

from __future__ import annotations

import argparse

from flowcore.commands.common import add_model_options, progress_bar, write_outputs


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("generate", help="generate motion from a text prompt",
                       description="Generate motion from a prompt on a skeleton (preset, T-pose BVH or character folder).")
    p.add_argument("--prompt", required=True, help='e.g. "a person walks forward happily"')
    p.add_argument("--frames", type=int, default=None, help="number of frames (default: 4 s at the model fps)")
    p.add_argument("--seconds", type=float, default=None, help="length in seconds (alternative to --frames)")
    p.add_argument("--skeleton", default="default", help="preset name, T-pose BVH file or Mixamo character folder")
    p.add_argument("--samples", type=int, default=1, help="number of samples (one batch)")
    p.add_argument("--solver", choices=["euler", "heun", "rk4"], default="rk4")
    p.add_argument("--w-text", type=float, default=2.0, help="text guidance weight (paper 2.0)")
    p.add_argument("--w-skel", type=float, default=1.0, help="skeleton guidance weight (paper 1.0)")
    add_model_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from flowcore import api

    engine = api.Engine.load(args.checkpoint)
    skel = api.resolve_skeleton(args.skeleton, engine.skeleton)
    with progress_bar("generate") as prog:
        motions = api.generate(engine, args.prompt, skel, frames=args.frames, seconds=args.seconds,
                               samples=args.samples, seed=args.seed, solver=args.solver, steps=args.steps,
                               w_text=args.w_text, w_skel=args.w_skel, postprocess=args.postprocess, progress=prog)
    write_outputs(motions, args.out, args.order)
    return 0
