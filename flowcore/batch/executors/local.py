"""The local executor: the job's tasks in this process (model phase) and its render worker pool —
`flowreel run` as it always was. A cluster member is a local run of one slice (`--shard`) and one
stage (`--stage`), stopped cleanly by SIGTERM / SIGUSR1 (flowcore.batch.executors.member)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from flowcore.batch.executors.base import JobExecutor, Outcome, RunOptions

#: exit status of a member told to stop by SIGUSR1 (requeue me) and by SIGTERM (preempted, cancelled)
EXIT_REQUEUE = 75
EXIT_TERMINATED = 143


class LocalExecutor(JobExecutor):
    name = "local"

    def run(self, job: Any, out_root: Path, options: RunOptions) -> Outcome:
        from flowcore.batch.executors.member import StopFlag
        from flowcore.batch.runner import Runner, default_executor

        stop = StopFlag.install() if options.stage is not None else None
        runner = Runner(job, out_root, None if options.merge else default_executor(), jobs=options.jobs,
                        force=options.force, shard=options.shard, merge=options.merge, only=options.only,
                        pages=options.pages, batch_tasks=options.batch_tasks, stage=options.stage,
                        progress=options.progress, should_stop=stop)
        result = runner.run()
        return outcome(result, runner, options, stop)


def outcome(result, runner, options: RunOptions, stop) -> Outcome:
    """Exit status, lines and summary of a local run. A stage member (`--stage`) exits 0 when it went
    through its slice (its tasks' failures are recorded in error.txt and run.json, not in the exit
    status, so the stages after it still run), 75 / 143 when a signal stopped it."""
    counts: dict[str, int] = {}
    for r in result.records.values():
        counts[r.status] = counts.get(r.status, 0) + 1
    failed = {k: r.error for k, r in result.records.items() if r.status == "failed"}
    lines = ["tasks: " + ", ".join(f"{v} {k}" for k, v in sorted(counts.items()))]
    for k, r in result.records.items():
        if r.status in ("failed", "blocked", "missing") and (
                (options.shard is None and not options.only) or r.status != "missing"):
            print(f"  {k}: {r.status}" + (f" ({r.error})" if r.error else ""), file=sys.stderr)
    lines.append(f"manifest: {result.manifest}")
    if result.index:
        lines.append(str(result.index))
    summary = {"out_dir": str(result.out_dir), "index": str(result.index) if result.index else None,
               "manifest": str(result.manifest), "ok": result.ok, "counts": counts, "failed": failed}
    if options.stage is not None:
        code = 0 if not runner.stopped else (EXIT_REQUEUE if stop.signal_name == "SIGUSR1" else EXIT_TERMINATED)
    elif options.shard is not None:
        code = 0 if not failed else 1
    elif options.only:  # tasks not asked for (and not needed) are not computed: they do not count
        code = 0 if all(result.records[t].status in ("done", "cached", "skipped") for t in runner.selected) else 1
    else:
        code = 0 if result.ok else 1
    return Outcome(code=code, lines=lines, summary=summary)
