"""`flowreel video JOB [--only ID ...]`: (re)build a job's supplementary videos (`videos:`) from the
outputs a run left, without running tasks or rebuilding pages. Sections whose content did not change
are reused from the cache; the index page's video block and run.json's "videos" are updated."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from flowcore.cli.common import add_root_options


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "video", help="build the job's supplementary videos from the outputs of its last run",
        description="Builds each entry of the job's `videos:` list into out/<job>/videos/<id>.mp4 (H.264, chapters, "
                    "+faststart) with a WebVTT file, a poster and a contact sheet, within its max_mb. Sections "
                    "are cached by content: changing one caption re-encodes that section only. Tasks that were "
                    "not run show a note in their cell; run `flowreel run JOB` first.")
    p.add_argument("job", type=Path, help="job file (YAML)")
    p.add_argument("--only", "--id", nargs="+", default=None, metavar="ID", dest="only",
                   help="build only these videos (ids of the job's `videos:` list)")
    add_root_options(p)
    p.add_argument("--json", action="store_true", help="print the videos' records (as in run.json) as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from flowcore.base.errors import FlowreelError
    from flowcore.batch.jobs import load_job
    from flowcore.batch.layout import Layout, run_lock
    from flowcore.batch.manifest import Floors, TaskRecord, load_unselected
    from flowcore.batch.pages import Pages
    from flowcore.batch.planning import code_versions, render_key
    from flowcore.batch.videos import build_job_videos, plan_job_videos

    job = load_job(args.job, data_root=args.data_root)
    if not plan_job_videos(job):
        raise FlowreelError(f"{args.job}: the job has no `videos:` list (see docs/VIDEO.md)")
    layout = Layout(job.output_dir(args.out_root))
    if not layout.root.is_dir():
        raise FlowreelError(f"{layout.root}: no outputs of this job yet; run `flowreel run {args.job}` first")
    records = {t: TaskRecord(t) for t in job.tasks}
    codes = code_versions()
    with run_lock(layout):
        load_unselected(job, layout, records)
        pages = Pages(job, layout, records, codes, Floors(layout, records),
                      lambda t, mkey, spec: render_key(t, mkey, spec, codes))
        results = build_job_videos(job, layout, records, codes, pages=pages, only=args.only)
    if args.json:
        print(json.dumps(results, indent=1))
    else:
        for r in results.values():
            if r.get("status") == "done" and (not args.only or r["id"] in args.only):
                print(layout.root / "videos" / r["file"])
    return 0 if all(r.get("status") == "done" for r in results.values()) else 1
