"""`flowreel check-render`: render reference frames of motions and compare them with golden PNGs.

    flowreel check-render walk.bvh.gz run.npz --golden tests/golden/          # compare (CI)
    flowreel check-render walk.bvh.gz --golden tests/golden/ --update         # (re)create goldens
    flowreel check-render walk.bvh.gz --golden g/ --frames 0,30,60 --report out/check/

Each motion gives golden files NAME_fFFFF.png (NAME = the file name without .bvh/.bvh.gz/.npz,
FFFF = output frame). Images pass when SSIM >= --ssim and PSNR >= --psnr. The report
(check-render.json + check-render.txt, per image: metrics, status, diff image for failures) goes to
--report (default: GOLDEN/../check-render-report). `--junit FILE` also writes a JUnit XML report
(one test case per clip and frame; failures carry the metrics and the diff image's path), which
GitLab, GitHub and Jenkins show natively. Goldens record the backend that drew them
(GOLDEN/goldens.json, written by --update); without --backend the check draws with that backend
(gl when there is no record: the project's goldens were drawn by GL). Exit codes: 0 all pass, 1 some
image fails or a golden is missing, 2 unusable input, 3 no off-screen OpenGL.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

RECORD = "goldens.json"   # in the golden folder: {"backend": "gl" | "raster"}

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
    p.add_argument("--junit", default=None, metavar="FILE", help="also write a JUnit XML report (one test case "
                                                                 "per clip and frame) to FILE")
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
        args.default_backend = recorded_backend(Path(args.golden))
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
    if args.update:
        backend = "raster" if rep.gl.get("platform") == "raster" else "gl"
        _write_atomic(Path(args.golden) / RECORD, json.dumps({"backend": backend}) + "\n")
    if args.junit:
        _write_atomic(Path(args.junit), junit_xml(rep))
        print(f"junit: {args.junit}")
    sys.stdout.write(rep.text())
    print(f"report: {rep.json_path}")
    return 0 if rep.ok else 1


def recorded_backend(golden: Path) -> str:
    """The backend the goldens in `golden` were drawn with (GOLDEN/goldens.json), "gl" without a record."""
    from flowcore.base.errors import InputError

    path = golden / RECORD
    if not path.is_file():
        return "gl"
    try:
        backend = json.loads(path.read_text()).get("backend")
    except (ValueError, AttributeError) as exc:
        raise InputError(f"not a JSON object with a 'backend' key ({exc})", str(path)) from None
    if backend not in ("gl", "raster"):
        raise InputError(f"backend {backend!r}; expected 'gl' or 'raster'", str(path))
    return backend


def junit_xml(rep: Any) -> str:
    """JUnit XML of a renderer.golden.GoldenReport: a testsuite "check-render", one testcase per clip
    (classname) and frame (name); fail / missing images are failures with the metrics (and the diff
    image's path) in the message and body. Text is escaped by ElementTree."""
    import xml.etree.ElementTree as ET

    results = rep.results
    failed = [r for r in results if r.status not in ("pass", "updated")]
    per = rep.seconds / max(1, len(results))
    suite = ET.Element("testsuite", name="check-render", tests=str(len(results)), failures=str(len(failed)),
                       errors="0", skipped="0", time=f"{rep.seconds:.3f}")
    props = ET.SubElement(suite, "properties")
    for k, v in (("backend", rep.gl.get("platform", "")), ("renderer", rep.gl.get("renderer", "")),
                 ("ssim_min", rep.ssim_min), ("psnr_min", rep.psnr_min)):
        ET.SubElement(props, "property", name=k, value=str(v))
    for r in results:
        case = ET.SubElement(suite, "testcase", classname=f"check-render.{r.name}", name=f"frame {r.frame}",
                             time=f"{per:.3f}")
        if r in failed:
            m = r.metrics
            msg = m.get("error") or (f"SSIM {m.get('ssim', 0):.4f} (tile {m.get('tile_ssim', 0):.3f}), "
                                     f"PSNR {m.get('psnr')}, changed px {m.get('changed_px')}")
            body = "\n".join(f"{k}: {v}" for k, v in (("golden", r.golden), ("actual", r.actual), ("diff", r.diff),
                                                      *sorted(m.items())))
            fail = ET.SubElement(case, "failure", message=f"{r.status}: {msg}", type=r.status)
            fail.text = body
    return ET.tostring(suite, encoding="unicode", xml_declaration=True) + "\n"


def _write_atomic(path: Path, text: str) -> None:
    """Write `text` to a temporary file beside `path`, then rename it over `path`."""
    import os
    import tempfile

    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, path)
