"""`flowreel data`: build and inspect the training-data cache.

    flowreel data build --data-root ../shared/data --out cache/data_v1 [--fps 30] [--window 120]
                        [--limit N] [--mirror] [--workers 2] [--sources bandai,mixamo]
                        [--characters Aj,Kaya] [--holdout-characters Goblin_m] [--strict]
    flowreel data info cache/data_v1

`build` reads Bandai-Namco 2 (`<root>/bandai2`) and Mixamo (`<root>/mixamo`) BVH files, maps them
onto flowreel22, resamples to one frame rate, encodes the dual features, writes clips.npz,
prompts.json, stats.npz and summary.json into --out (see flowcore/training/data.py), prints a human
summary and writes the JSON manifest (summary.json) beside it.
"""

from __future__ import annotations

import argparse
import json
import sys

HELP = "build the training-data cache from BVH folders (and show a cache's summary)"


def _csv(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("data", help=HELP, description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="data_command", metavar="SUBCOMMAND")
    b = sub.add_parser("build", help="build a cache directory from a data root",
                       description="Build the training cache: clips.npz, prompts.json, stats.npz, summary.json.")
    b.add_argument("--data-root", required=True, metavar="DIR",
                   help="folder holding bandai2/ and/or mixamo/ (e.g. ../shared/data)")
    b.add_argument("--out", required=True, metavar="DIR", help="cache directory to write (created if needed)")
    b.add_argument("--fps", type=float, default=30.0,
                   help="model frame rate; every clip is resampled to it (default 30: Bandai's native rate, "
                        "exactly half of Mixamo's 60)")
    b.add_argument("--window", type=int, default=120,
                   help="training window in frames, recorded in the summary as MotionWindows' default (default 120)")
    b.add_argument("--limit", type=int, default=None, metavar="N",
                   help="small build: at most N Bandai clips and N Mixamo motions (on every selected character)")
    b.add_argument("--mirror", nargs="?", const="bandai,mixamo", default="", type=str, metavar="SOURCES",
                   help="also add the left/right mirror image of every clip (prompts: left <-> right); "
                        "optionally only for a comma list of sources, e.g. --mirror mixamo")
    b.add_argument("--workers", type=int, default=2, help="processes reading files in parallel (default 2)")
    b.add_argument("--sources", type=_csv, default=["bandai", "mixamo"], metavar="LIST",
                   help="comma list of datasets to include: bandai, mixamo (default both)")
    b.add_argument("--characters", type=_csv, default=None, metavar="LIST",
                   help="comma list of Mixamo characters to include (default all)")
    b.add_argument("--holdout-characters", type=_csv, default=None, metavar="LIST",
                   help="Mixamo characters kept entirely for test (default from flowcore/training/prompts/mixamo.yaml)")
    b.add_argument("--strict", action="store_true", help="stop at the first unreadable file instead of skipping it")
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    b.set_defaults(func=run_build)
    i = sub.add_parser("info", help="print a cache's summary", description="Print summary.json of a cache.")
    i.add_argument("cache", metavar="DIR")
    i.add_argument("--json", action="store_true", help="print the raw JSON")
    i.set_defaults(func=run_info)
    p.set_defaults(func=lambda args: (p.print_help(), 1)[1])


def _print_summary(s: dict) -> None:
    print(f"{s['clips']} clips, {s['frames']} frames, {s['hours']:.2f} h at {s['fps']:g} fps "
          f"(window {s['window']}, mirror: {', '.join(s['mirror']) or 'off'})")
    for sp, d in s["splits"].items():
        src = ", ".join(f"{k} {v['clips']} clips/{v['motions']} motions" for k, v in d["by_source"].items())
        print(f"  {sp:5s}: {d['clips']:5d} clips {d['frames']:7d} frames {d['hours']:6.2f} h  "
              f"characters {', '.join(d['characters']) or '-'}  [{src}]")
    mx = s.get("mixamo", {})
    if mx.get("holdout_characters"):
        print(f"  held-out characters: {', '.join(mx['holdout_characters'])}; test motions: "
              f"{len(mx['test_motions'])}, val motions: {len(mx['val_motions'])}; test clips unseen in both: "
              f"{mx['test_clips_unseen_character_and_motion']}")
    if s.get("skipped"):
        print(f"  skipped {len(s['skipped'])} files (see summary.json), first: {s['skipped'][0]['path']}: "
              f"{s['skipped'][0]['error']}")
    print(f"  build time {s['build_seconds']:.1f} s")


def run_build(args: argparse.Namespace) -> int:
    from pathlib import Path

    from flowcore.training.data import build_cache

    summary = build_cache(args.data_root, args.out, fps=args.fps, window=args.window, limit=args.limit,
                          mirror=_csv(args.mirror), workers=max(1, args.workers), sources=args.sources,
                          characters=args.characters, holdout_characters=args.holdout_characters,
                          strict=args.strict, progress=not args.quiet)
    _print_summary(summary)
    print(f"wrote {Path(args.out) / 'clips.npz'}, prompts.json, stats.npz, summary.json")
    return 0


def run_info(args: argparse.Namespace) -> int:
    from pathlib import Path

    from flowcore.base.errors import InputError

    path = Path(args.cache) / "summary.json"
    try:
        s = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"cannot read cache summary: {exc}", path) from exc
    if args.json:
        json.dump(s, sys.stdout, indent=1)
        print()
    else:
        _print_summary(s)
    return 0
