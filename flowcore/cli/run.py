"""`flowreel run JOB`: run a job file end to end and print the path of its index page."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from flowcore.base import defaults as D
from flowcore.cli.common import add_root_options, check_number, set_threads


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "run", help="run a job file: generate/edit/retarget, render, build pages and studies",
        description="Runs every task of JOB (dependencies first), renders videos in worker processes, and "
                    "writes out/<job>/index.html, comparison pages, study packages and run.json. Unchanged "
                    "tasks are skipped (content-addressed cache); an interrupted run resumes where it stopped.")
    p.add_argument("job", type=Path, help="job file (YAML)")
    add_root_options(p)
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
    p.add_argument("--executor", choices=("local", "slurm"), default=None,
                   help="where tasks run: local (this machine's worker pool) or slurm (stages as job arrays, "
                        "see docs/CLUSTER.md); default: the job file's executor.kind, else local")
    p.add_argument("--wait", action="store_true",
                   help="slurm: block until the merge is done, showing progress (default: submit and return)")
    p.add_argument("--members", type=int, default=None, metavar="N",
                   help="slurm: array members (slices) per stage (default: the job file's executor.members)")
    p.add_argument("--stage", default=None, help=argparse.SUPPRESS)  # a cluster member's stage: model:K | render
    p.add_argument("--json", action="store_true", help="print a JSON summary instead of text")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from flowcore.batch.executors import RunOptions
    from flowcore.batch.jobs import load_job
    from flowcore.batch.planning import parse_shard
    from flowcore.batch.runner import parse_stage, run_job

    check_number("--threads", args.threads, lo=1, hi=256)
    check_number("--batch", args.batch, lo=1, hi=1024)
    if args.members is not None:
        check_number("--members", args.members, lo=1, hi=10_000)
    parse_stage(args.stage)  # a clear error before any work
    job = load_job(args.job, data_root=args.data_root)
    shard = parse_shard(args.shard) if args.shard else None
    if not args.merge:
        set_threads(args.threads)
    options = RunOptions(executor=args.executor, jobs=args.jobs, batch_tasks=args.batch, threads=args.threads,
                         force=args.force, only=args.only, shard=shard, merge=args.merge, pages=not args.no_pages,
                         stage=args.stage, data_root=args.data_root, wait=args.wait, members=args.members)
    outcome = run_job(job, args.out_root, options)
    if args.json:
        print(json.dumps(outcome.summary, indent=1))
    else:
        for line in outcome.lines:
            print(line)
    return outcome.code
