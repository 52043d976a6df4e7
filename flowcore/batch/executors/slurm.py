"""The Slurm executor: a job's stages as Slurm job arrays with dependencies, through `sbatch` directly.

Why sbatch and not submitit: submitit pickles a Python function into each job (this project never
unpickles what it did not write, and a pickle ties members to one interpreter), learns job states
from `sacct` (which needs slurmdbd; a small cluster or this project's test cluster has none) and has
no job arrays that depend member-to-member on another array (`aftercorr`). A member here is a plain
`flowreel run --shard I/N --stage S` in a short bash script anyone can read and resubmit by hand.

Stages: one per dependency depth of the tasks (`model:0` imports and generations, `model:1` edits
and retargets of those, ...; no renders), then `render`, each of `members` slices (the existing
--shard I/N: whole source-linked groups of tasks per slice, so member i of a stage needs only member
i of the stage before). Consecutive stages that ask for the same resources are one array whose
members do them in turn (`model:0+model:1+render` by default: one process start and one queue wait
per member instead of three); stages that differ (a GPU for the model, none for rendering) are
arrays of their own, member i after member i of the one before: `--dependency=aftercorr`. Then one
`pages` job (`--dependency=afterany` on all arrays: pages and run.json from every member, failed or
not; the comparison rows no member could render alone, on its `cpus` as render workers). A
member goes through its whole slice; a task that fails is recorded (error.txt, run.json) and the
member still exits 0. A member that crashes is requeued `retries` times; one stopped by SIGUSR1
(`--signal=B:USR1@120`, before its time limit) requeues itself; SIGTERM (preemption with
PreemptMode=REQUEUE, scancel) stops it after the current task. Only members with missing work are
submitted, so a rerun after a failure or a `scancel` redoes only those.
"""

from __future__ import annotations

import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

from flowcore.base.atomic import atomic_write_text
from flowcore.base.defaults import OUT_ROOT
from flowcore.base.errors import FlowreelError, InputError
from flowcore.batch.executors.base import JobExecutor, Outcome, RunOptions
from flowcore.batch.executors.local import EXIT_REQUEUE, EXIT_TERMINATED
from flowcore.batch.executors.state import (ACTIVE, WRAPPER_PREFIX, active, read_submission, slurm_states,
                                            submission_path)
from flowcore.batch.layout import Layout, check_writable

#: seconds before a member's time limit at which Slurm sends it SIGUSR1 (finish the task, requeue)
SIGNAL_GRACE_S = 120
_SBATCH_OPTS = {"partition": "--partition", "account": "--account", "qos": "--qos", "time": "--time",
                "cpus": "--cpus-per-task", "mem": "--mem"}


def sbatch_resources(res: dict[str, Any]) -> list[str]:
    """sbatch options of a stage's resources (flowcore.batch.jobfile.executor_schema)."""
    out = [f"{_SBATCH_OPTS[k]}={v}" for k, v in res.items() if k in _SBATCH_OPTS]
    if res.get("gpus"):
        out.append(f"--gres=gpu:{int(res['gpus'])}")
    return out


def plan_stages(job: Any, selected: list[str], records: dict, depth: dict[str, int]) -> list[str]:
    """The stages this submission runs: model depths from the shallowest task not made yet to the
    deepest selected, then render when any selected task renders a file."""
    from flowcore.batch.planning import render_files

    todo = [t for t in selected if records[t].status != "cached"]
    if not todo:
        return []
    lo, hi = min(depth[t] for t in todo), max(depth[t] for t in selected)
    stages = [f"model:{k}" for k in range(lo, hi + 1)]
    if any(render_files(job.tasks[t]) for t in selected):
        stages.append("render")
    return stages


def fuse_stages(stages: list[str], resources: Callable[[str], dict[str, Any]]) -> list[str]:
    """Consecutive stages whose resources (`resources(kind)`, kind 'model' or 'render') are equal,
    joined by '+' into one: ['model:0', 'model:1', 'render'] -> ['model:0+model:1+render'], or
    ['model:0+model:1', 'render'] when rendering asks for other resources than the model."""
    out: list[str] = []
    last: dict[str, Any] | None = None
    for st in stages:
        res = resources(st.split(":")[0])
        if out and res == last:
            out[-1] += "+" + st
        else:
            out.append(st)
        last = res
    return out


def stage_file(stage: str) -> str:
    """The file name part of a stage's script, logs and failure records: 'model:0+render' -> 'model-0+render'."""
    return stage.replace(":", "-")


def member_script(stage: str, cmd: list[str], n: int, retries: int, layout: Layout) -> str:
    """The bash script of one stage's members: runs `cmd` (the member's `flowreel run`) for slice
    SLURM_ARRAY_TASK_ID+1 of n, forwards SIGUSR1 / SIGTERM to it, requeues it after SIGUSR1 or a
    crash (up to `retries`), and records a final failure in slurm/failed/ for status and run.json."""
    file = stage_file(stage)
    failed = layout.root / "slurm" / "failed"
    log = layout.root / "slurm" / "logs" / f"{file}-"
    q = shlex.quote
    return f"""#!/bin/bash
# flowreel member script: stage {stage} of {q(str(layout.root))} (written by flowreel run --executor slurm)
set -u
k=${{SLURM_ARRAY_TASK_ID:-0}}
i=$((k + 1))
restarts=${{SLURM_RESTART_COUNT:-0}}
say() {{ echo "{WRAPPER_PREFIX} member $i/{n} stage {stage}: $*"; }}
say "start on $(hostname) at $(date -u +%FT%TZ) (restart $restarts)"
export PYTHONUNBUFFERED=1
{' '.join(q(c) for c in cmd)} --shard "$i/{n}" &
child=$!
trap 'kill -USR1 $child 2>/dev/null' USR1
trap 'kill -TERM $child 2>/dev/null' TERM
rc=0
while kill -0 $child 2>/dev/null; do wait $child; rc=$?; done
fail={q(str(failed))}/{file}-$k.json
if [ $rc -eq 0 ]; then rm -f "$fail"; say "done"; exit 0; fi
if [ $rc -eq {EXIT_REQUEUE} ] || {{ [ $rc -ne {EXIT_TERMINATED} ] && [ "$restarts" -lt {retries} ]; }}; then
    say "exit $rc: requeued (restart $((restarts + 1)) of {retries} for failures)"
    if scontrol requeue "${{SLURM_ARRAY_JOB_ID:-$SLURM_JOB_ID}}_$k"; then sleep 300; fi
fi
mkdir -p {q(str(failed))}
printf '{{"stage": "%s", "stage_name": "%s", "index": %d, "exit": %d, "job": "%s", "log": "%s"}}\\n' \\
    {q(file)} {q(stage)} "$k" "$rc" "${{SLURM_ARRAY_JOB_ID:-$SLURM_JOB_ID}}_$k" {q(str(log))}"$k.log" > "$fail.tmp" \\
    && mv -f "$fail.tmp" "$fail"
say "failed with exit $rc"
exit $rc
"""


def pages_script(cmd: list[str], layout: Layout) -> str:
    q = shlex.quote
    return f"""#!/bin/bash
# flowreel merge: pages, studies and run.json of {q(str(layout.root))} from every member
set -u
echo "{WRAPPER_PREFIX} pages: start on $(hostname) at $(date -u +%FT%TZ)"
export PYTHONUNBUFFERED=1
{' '.join(q(c) for c in cmd)}
rc=$?
# exit 1: pages and run.json built, some task failed or is missing (run.json, flowreel status say which)
if [ $rc -eq 1 ]; then echo "{WRAPPER_PREFIX} pages: built; some tasks failed or are missing"; exit 0; fi
echo "{WRAPPER_PREFIX} pages: exit $rc"
exit $rc
"""


def sbatch(args: list[str], script: Path) -> str:
    """Submit; the job id. A refusal is one error naming sbatch's own message."""
    try:
        res = subprocess.run(["sbatch", "--parsable", *args, str(script)], capture_output=True, text=True,
                             timeout=120)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise FlowreelError(f"sbatch could not be run: {exc}") from None
    if res.returncode != 0:
        raise FlowreelError(f"sbatch refused {script.name}: {(res.stderr or res.stdout).strip()}")
    return res.stdout.strip().split(";")[0]


class SlurmExecutor(JobExecutor):
    name = "slurm"

    def run(self, job: Any, out_root: Path, options: RunOptions) -> Outcome:
        if shutil.which("sbatch") is None:
            raise InputError("--executor slurm: sbatch is not on PATH (no Slurm client here; "
                             "for a test cluster on this machine: bash scripts/cluster.sh up)")
        if options.shard is not None or options.merge or options.stage is not None:
            raise InputError("--executor slurm runs the whole job; --shard, --merge and --stage are what "
                             "its members run")
        layout = Layout(job.output_dir(out_root))
        check_writable(layout.root)
        prev = read_submission(layout)
        if prev is not None:
            still = active(prev)
            if still:
                raise InputError(f"this job's earlier submission is still queued or running (Slurm jobs "
                                 f"{', '.join(still[:6])}); follow it with `flowreel status {job.file}` or "
                                 f"stop it with scancel {' '.join(sorted({s.split('_')[0] for s in still}))}")
        sub = self.submit(job, out_root, layout, options)
        if not options.wait:
            lines = [f"submitted to Slurm: {len(sub['stages'])} job(s) for member(s) "
                     f"{', '.join(str(k + 1) for k in sub['indices']) or '-'} of {sub['members']}: "
                     + ", ".join(f"{s['name']}={s['job_id']}" for s in sub["stages"]),
                     f"follow with: flowreel status {job.file}" + (f" --out-root {out_root}" if str(out_root) != OUT_ROOT
                                                                    else "")]
            return Outcome(code=0, lines=lines, summary={"submission": sub})
        return self.follow(job, out_root, layout, sub, options)

    # ---- submission
    def submit(self, job: Any, out_root: Path, layout: Layout, options: RunOptions) -> dict:
        from flowcore.batch.planning import shard_assignment, sha256_file
        from flowcore.batch.runner import Runner, default_executor

        block = job.executor
        n = int(options.members or block.members)
        runner = Runner(job, out_root, default_executor(), force=options.force, only=options.only)
        records = runner.survey()
        assign = shard_assignment(job, n)
        indices = sorted({assign[t] - 1 for t in runner.selected if records[t].status != "cached"})
        stages = fuse_stages(plan_stages(job, runner.selected, records, runner.depth), block.resources)
        sdir = layout.root / "slurm"
        (sdir / "logs").mkdir(parents=True, exist_ok=True)
        for f in (sdir / "failed").glob("*.json"):  # this submission's members record their own
            f.unlink(missing_ok=True)
        base = [sys.executable, "-m", "flowcore.cli.main", "run", str(Path(job.file).resolve()),
                "--out-root", str(Path(out_root).resolve()), "--data-root", str(job.data_root),
                "--executor", "local"]
        extra: list[str] = []
        if options.only:
            extra += ["--only", *options.only]
        if options.batch_tasks:
            extra += ["--batch", str(options.batch_tasks)]
        throttle = f"%{block.max_parallel}" if block.max_parallel else ""
        array = ",".join(str(k) for k in indices)
        record: dict[str, Any] = {"format": "flowreel-slurm", "version": 1, "job_file": str(job.file),
                                  "job_sha256": sha256_file(job.file), "members": n, "indices": indices,
                                  "submitted": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                                  "stages": []}
        prev_id = None
        array_ids: list[str] = []
        name = f"flowreel-{job.name}"[:40]
        try:
            for stage in stages:
                res = block.resources(stage.split(":")[0])  # a fused stage's parts all ask for these
                cpus = int(res.get("cpus", 1))
                cmd = base + ["--stage", stage, "--no-pages", "--jobs", str(cpus), "--threads", str(cpus)] + extra
                if options.force:  # forced tasks: recomputed in their own stage
                    cmd += ["--force", *options.force]
                file = stage_file(stage)
                script = sdir / f"{file}.sh"
                atomic_write_text(script, member_script(stage, cmd, n, block.retries, layout))
                args = [f"--job-name={name}-{file}", f"--array={array}{throttle}", "--requeue",
                        f"--signal=B:USR1@{SIGNAL_GRACE_S}", "--open-mode=append", f"--chdir={os.getcwd()}",
                        f"--output={sdir / 'logs' / f'{file}-%a.log'}", *sbatch_resources(res)]
                if prev_id is not None:
                    args += [f"--dependency=aftercorr:{prev_id}", "--kill-on-invalid-dep=yes"]
                prev_id = sbatch(args, script)
                array_ids.append(prev_id)
                record["stages"].append({"name": stage, "file": file, "job_id": prev_id, "indices": indices,
                                         "script": str(script)})
            if options.pages:
                script = sdir / "pages.sh"
                cpus = int(block.resources("pages").get("cpus", 1))  # the row renders go to that many workers
                cmd = base + ["--merge", "--jobs", str(cpus), "--threads", str(cpus)]
                atomic_write_text(script, pages_script(cmd, layout))
                args = [f"--job-name={name}-pages", "--open-mode=append", f"--chdir={os.getcwd()}",
                        f"--output={sdir / 'logs' / 'pages-0.log'}", *sbatch_resources(block.resources("pages"))]
                if array_ids:
                    args.append("--dependency=afterany:" + ":".join(array_ids))
                jid = sbatch(args, script)
                record["stages"].append({"name": "pages", "file": "pages", "job_id": jid, "indices": None,
                                         "script": str(script)})
        except BaseException:
            if array_ids:  # half a submission would wait forever on what is not there
                subprocess.run(["scancel", *array_ids], capture_output=True)
            raise
        atomic_write_text(submission_path(layout), json.dumps(record, indent=1) + "\n")
        return record

    # ---- --wait
    def follow(self, job: Any, out_root: Path, layout: Layout, sub: dict, options: RunOptions) -> Outcome:
        """Block until every job of `sub` left the queue, printing progress when it changes; then the
        merge's run.json decides the exit status (with --no-pages, the cache: every selected task made)."""
        ids = [s["job_id"] for s in sub["stages"]]
        total = len(job.tasks)
        t0, last = time.monotonic(), ""
        while True:
            states = slurm_states(ids)
            counts: dict[str, int] = {}
            for v in states.values():
                counts[v["state"].lower()] = counts.get(v["state"].lower(), 0) + 1
            made = sum(1 for t in job.tasks if layout.task_json(t).is_file())
            line = (f"[{time.monotonic() - t0:5.0f} s] tasks recorded {made}/{total}; jobs: "
                    + ", ".join(f"{v} {k}" for k, v in sorted(counts.items())))
            if line.split("]", 1)[1] != last:
                print(line, file=sys.stderr, flush=True)
                last = line.split("]", 1)[1]
            if not any(v["state"] in ACTIVE for v in states.values()):
                break
            time.sleep(options.poll_s)
        if not options.pages:
            return self._cache_outcome(job, out_root, layout, sub, options)
        try:
            man = json.loads(layout.run_json.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            man = None
        if man is None or man.get("finished", "") < sub["submitted"]:
            return Outcome(code=1, lines=[f"the merge did not write {layout.run_json}; see flowreel status "
                                          f"{job.file}"], summary={"submission": sub})
        tasks = man.get("tasks", {})
        counts = {}
        for r in tasks.values():
            counts[r["status"]] = counts.get(r["status"], 0) + 1
        failed = {k: r.get("error") for k, r in tasks.items() if r["status"] == "failed"}
        for k, e in failed.items():
            print(f"  {k}: failed ({e})", file=sys.stderr)
        ok = all(r["status"] in ("done", "cached", "skipped") for r in tasks.values())
        lines = ["tasks: " + ", ".join(f"{v} {k}" for k, v in sorted(counts.items())),
                 f"manifest: {layout.run_json}"]
        if layout.root.joinpath("index.html").is_file():
            lines.append(str(layout.root / "index.html"))
        return Outcome(code=0 if ok else 1, lines=lines,
                       summary={"out_dir": str(layout.root), "manifest": str(layout.run_json), "ok": ok,
                                "counts": counts, "failed": failed, "submission": sub})

    @staticmethod
    def _cache_outcome(job: Any, out_root: Path, layout: Layout, sub: dict, options: RunOptions) -> Outcome:
        """--wait --no-pages: no merge writes run.json, so the cache says what was made (and the
        members' error.txt files or failure records why not)."""
        from flowcore.batch.executors.state import member_failures
        from flowcore.batch.runner import Runner, default_executor

        runner = Runner(job, out_root, default_executor(), only=options.only)
        records = runner.survey()
        died = member_failures(job, layout)
        counts: dict[str, int] = {}
        failed: dict[str, str | None] = {}
        for t in runner.selected:
            r = records[t]
            state = "done" if r.status == "cached" else r.status
            counts[state] = counts.get(state, 0) + 1
            if state != "done":
                failed[t] = r.error or died.get(t) or state
                print(f"  {t}: {state} ({failed[t]})", file=sys.stderr)
        lines = ["tasks: " + ", ".join(f"{v} {k}" for k, v in sorted(counts.items())), f"out: {layout.root}"]
        return Outcome(code=0 if not failed else 1, lines=lines,
                       summary={"out_dir": str(layout.root), "ok": not failed, "counts": counts, "failed": failed,
                                "submission": sub})
