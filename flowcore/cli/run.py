"""`flowreel run JOB`: run a job file end to end and print the path of its index page."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from flowcore.base import defaults as D
from flowcore.cli.common import check_number, set_threads


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "run", help="run a job file: generate/edit/retarget, render, build pages and studies",
        description="Runs every task of JOB (dependencies first), renders videos in worker processes, and "
                    "writes out/<job>/index.html, comparison pages, study packages and run.json. Unchanged "
                    "tasks are skipped (content-addressed cache); an interrupted run resumes where it stopped.")
    p.add_argument("job", type=Path, help="job file (YAML)")
    p.add_argument("--out-root", type=Path, default=Path("out"), help="output root (default: out)")
    p.add_argument("--data-root", type=Path, default=None,
                   help="folder for ${data_root} in the job (default: $FLOWREEL_DATA_ROOT or ../shared/data)")
    p.add_argument("--jobs", "-j", type=int, default=D.RENDER_JOBS, metavar="N",
                   help=f"render worker processes (default {D.RENDER_JOBS}; 1 = render in this process)")
    p.add_argument("--batch", type=int, default=D.BATCH_TASKS, metavar="N",
                   help=f"most generate tasks sampled together (default {D.BATCH_TASKS}; 1 = one at a time)")
    p.add_argument("--threads", type=int, default=D.THREADS, metavar="N",
                   help=f"torch threads of the model phase (default {D.THREADS}, see flowcore.base.defaults.THREADS)")
    p.add_argument("--force", nargs="*", default=None, metavar="ID",
                   help="redo these tasks (ids or expanded ids) even if cached; no ids: redo everything")
    p.add_argument("--only", nargs="+", default=None, metavar="ID", help="run only these tasks (and what they need)")
    p.add_argument("--shard", default=None, metavar="I/N",
                   help="run shard I of N (1-based) of the tasks, for cluster array jobs; then run --merge")
    p.add_argument("--merge", action="store_true", help="build pages and studies from all shards' outputs")
    p.add_argument("--no-pages", action="store_true", help="skip pages and study packages")
    p.add_argument("--json", action="store_true", help="print a JSON summary instead of text")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from flowcore.batch.jobs import load_job
    from flowcore.batch.planning import parse_shard
    from flowcore.batch.runner import Runner, default_executor

    check_number("--threads", args.threads, lo=1, hi=256)
    check_number("--batch", args.batch, lo=1, hi=1024)
    job = load_job(args.job, data_root=args.data_root)
    shard = parse_shard(args.shard) if args.shard else None
    if not args.merge:
        set_threads(args.threads)
    executor = None if args.merge else default_executor()
    runner = Runner(job, args.out_root, executor, jobs=args.jobs, force=args.force, shard=shard,
                    merge=args.merge, only=args.only, pages=not args.no_pages,
                    batch_tasks=args.batch)
    result = runner.run()
    counts: dict[str, int] = {}
    for r in result.records.values():
        counts[r.status] = counts.get(r.status, 0) + 1
    if args.json:
        print(json.dumps({"out_dir": str(result.out_dir), "index": str(result.index) if result.index else None,
                          "manifest": str(result.manifest), "ok": result.ok, "counts": counts,
                          "failed": {k: r.error for k, r in result.records.items() if r.status == "failed"}},
                         indent=1))
    else:
        print("tasks: " + ", ".join(f"{v} {k}" for k, v in sorted(counts.items())))
        for k, r in result.records.items():
            if r.status in ("failed", "blocked", "missing") and (
                    (shard is None and not args.only) or r.status != "missing"):
                print(f"  {k}: {r.status}" + (f" ({r.error})" if r.error else ""), file=sys.stderr)
        print(f"manifest: {result.manifest}")
        if result.index:
            print(result.index)
    if shard is not None:
        return 0 if all(r.status != "failed" for r in result.records.values()) else 1
    if args.only:  # tasks not asked for (and not needed) are not computed: they do not count
        return 0 if all(result.records[t].status in ("done", "cached", "skipped") for t in runner.selected) else 1
    return 0 if result.ok else 1
