"""`flowreel check-render`: render reference frames of motions and compare them with golden PNGs.

    flowreel check-render walk.bvh.gz run.npz --golden tests/golden/          # compare (CI)
    flowreel check-render walk.bvh.gz --golden tests/golden/ --update         # (re)create goldens
    flowreel check-render walk.bvh.gz --golden g/ --frames 0,30,60 --report out/check/

Each motion gives golden files NAME_fFFFF.png (NAME = the file name without .bvh/.bvh.gz/.npz,
FFFF = output frame). Images pass when SSIM >= --ssim and PSNR >= --psnr. The report
(check-render.json + check-render.txt, per image: metrics, status, diff image for failures) goes to
--report (default: GOLDEN/../check-render-report). Exit codes: 0 all pass, 1 some image fails or a
golden is missing, 2 unusable input, 3 no off-screen OpenGL.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = "compare rendered reference frames with golden PNGs (SSIM/PSNR), for CI"


def _frames(text: str) -> list[int]:
    try:
        out = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--frames must be comma-separated frame numbers, got {text!r}") from None
    if not out or min(out) < 0:
        raise argparse.ArgumentTypeError(f"--frames needs non-negative frame numbers, got {text!r}")
    return out


def register(subparsers: argparse._SubParsersAction) -> None:
    from flowcore.cli.render import add_render_options

    p = subparsers.add_parser("check-render", help=HELP, description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("motions", nargs="+", metavar="MOTION", help="flowreel .npz motion files or .bvh/.bvh.gz files")
    p.add_argument("--golden", required=True, metavar="DIR", help="folder of golden PNGs")
    p.add_argument("--report", default=None, metavar="DIR", help="report folder (default GOLDEN/../check-render-report)")
    p.add_argument("--frames", type=_frames, default=None, help="output frames to check (default: 3 spread over each clip)")
    p.add_argument("--update", action="store_true", help="write the goldens instead of comparing")
    p.add_argument("--ssim", type=float, default=None, help="minimum SSIM (default 0.985)")
    p.add_argument("--psnr", type=float, default=None, help="minimum PSNR in dB (default 32)")
    add_render_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from flowcore.batch.character import motion_to_character
    from flowcore.cli.render import _stem, load_motion_checked, settings_from_args
    from flowcore.base.errors import InputError
    from renderer import Scene
    from renderer.errors import GLUnavailableError, RenderInputError
    from renderer.golden import PSNR_MIN, REFERENCE_SETTINGS, SSIM_MIN, GoldenCase, check_scenes

    try:
        settings, notes = settings_from_args(args, REFERENCE_SETTINGS)
        for n in notes:
            print(f"flowreel check-render: note: {n}", file=sys.stderr)
        cases = []
        seen: set[str] = set()
        for path in args.motions:
            m = load_motion_checked(path, args.topology, args.topology_map, args.up, args.scale)
            name = _stem(path)
            if name in seen:
                raise InputError(f"two motions named {name!r}; golden file names would collide", path)
            seen.add(name)
            ch = motion_to_character(m, label=name, style=args.style)
            cases.append(GoldenCase(name=name, scene=Scene([ch]), frames=args.frames))
        rep = check_scenes(cases, Path(args.golden), args.report, settings=settings, update=args.update,
                           ssim_min=SSIM_MIN if args.ssim is None else args.ssim,
                           psnr_min=PSNR_MIN if args.psnr is None else args.psnr)
    except GLUnavailableError as exc:
        print(f"flowreel check-render: error: {exc}", file=sys.stderr)
        return 3
    except RenderInputError as exc:
        raise InputError(str(exc)) from exc
    sys.stdout.write(rep.text())
    print(f"report: {rep.json_path}")
    return 0 if rep.ok else 1
