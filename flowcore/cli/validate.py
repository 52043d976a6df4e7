"""`flowreel validate JOB...`: check job files without running anything; print the resolved plan."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from flowcore.cli.common import add_root_options


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "validate", help="check job files and print the resolved task plan (runs nothing)",
        description="Parse and check job files: unknown keys, wrong types, unknown task references, cycles, "
                    "duplicate ids, unreadable files and unsafe output paths are reported with file:line:column. "
                    "Prints the expanded plan (sweeps and samples resolved, defaults applied) in run order.")
    p.add_argument("jobs", nargs="+", type=Path, metavar="JOB", help="job file(s) (YAML)")
    add_root_options(p, "output root, for display")
    p.add_argument("--json", action="store_true", help="print the resolved plan(s) as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from flowcore.base.errors import FlowreelError
    from flowcore.batch.jobs import load_job, plan_text

    results, failed = [], 0
    for path in args.jobs:
        try:
            job = load_job(path, data_root=args.data_root)
            job.output_dir(args.out_root)  # refuses symlinks that lead outside the output root
        except FlowreelError as exc:
            failed += 1
            print(f"flowreel validate: error: {exc}", file=sys.stderr)
            results.append({"file": str(path), "ok": False, "error": str(exc)})
            continue
        if args.json:
            results.append({"file": str(path), "ok": True, "job": job.to_dict()})
        else:
            print(plan_text(job, args.out_root))
            print(f"ok: {path}")
    if args.json:
        print(json.dumps(results[0] if len(results) == 1 else results, indent=1))
    return 2 if failed else 0
