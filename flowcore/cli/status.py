"""`flowreel status JOB`: what of a job is done, running, queued and failed, and why each failure.

From the cache (a task is done when its task.json holds its current keys and its files are intact),
the manifest and error.txt files, and, for a job submitted with `--executor slurm`, the submission
record and Slurm (`scontrol show job`, `sacct` where accounting is set up)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from flowcore.cli.common import add_root_options


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "status", help="what of a job is done, running, queued or failed (local or Slurm runs)",
        description="Reads the cache, run.json and error files of JOB's output folder, and Slurm's queue for "
                    "a job submitted with --executor slurm; lists each failure with its log and last line. "
                    "Exit status 0 when nothing failed, 1 when something did.")
    p.add_argument("job", type=Path, help="job file (YAML)")
    add_root_options(p)
    p.add_argument("--json", action="store_true", help="print the status as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from flowcore.batch.executors.status import job_status, status_lines
    from flowcore.batch.jobs import load_job

    job = load_job(args.job, data_root=args.data_root)
    st = job_status(job, args.out_root)
    if args.json:
        print(json.dumps(st, indent=1))
    else:
        print("\n".join(status_lines(st)))
    return 1 if st["counts"].get("failed") or st["failed_members"] else 0
