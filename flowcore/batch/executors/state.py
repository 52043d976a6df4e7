"""What a job's tasks and cluster members are doing: from the cache (flowcore.batch.runner.Runner.survey),
the submission record (`<out>/slurm/submission.json`, written by flowcore.batch.executors.slurm) and
Slurm itself (`scontrol show job`, which knows finished jobs for MinJobAge seconds; `sacct` where
accounting is set up). Used by `flowreel status`, `flowreel run --wait` and the merge's run.json."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path
from typing import Any

from flowcore.batch.layout import Layout

ACTIVE = {"PENDING", "RUNNING", "REQUEUED", "CONFIGURING", "COMPLETING", "SUSPENDED", "RESIZING",
          "REQUEUE_HOLD", "REQUEUE_FED", "SIGNALING", "STAGE_OUT", "STOPPED"}
#: lines the member script writes itself (not the member's own output)
WRAPPER_PREFIX = "flowreel member:"
_FIELD_RE = re.compile(r"(\w+)=(\S*)")


def submission_path(layout: Layout) -> Path:
    return layout.root / "slurm" / "submission.json"


def read_submission(layout: Layout) -> dict | None:
    """The last submission of this job's output folder, or None (never submitted, unreadable)."""
    try:
        sub = json.loads(submission_path(layout).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return sub if isinstance(sub, dict) and sub.get("format") == "flowreel-slurm" else None


def _indices(text: str) -> list[int]:
    """'3' / '0-3%2' / '0,2,5-6' -> the array indices."""
    out: list[int] = []
    for part in text.split("%")[0].split(","):
        a, _, b = part.partition("-")
        if a.isdigit():
            out.extend(range(int(a), int(b) + 1) if b.isdigit() else [int(a)])
    return out


def slurm_states(job_ids: list[str]) -> dict[tuple[str, int | None], dict[str, str]]:
    """(job id, array index or None) -> {state, reason, exit, restarts} of the jobs Slurm still knows."""
    out: dict[tuple[str, int | None], dict[str, str]] = {}
    if not job_ids or shutil.which("scontrol") is None:
        return out
    for jid in job_ids:
        try:
            res = subprocess.run(["scontrol", "show", "job", "-o", str(jid)], capture_output=True, text=True,
                                 timeout=30)
        except (OSError, subprocess.TimeoutExpired):
            continue
        for line in res.stdout.splitlines():
            f = dict(_FIELD_RE.findall(line))
            if "JobState" not in f:
                continue
            info = {"state": f["JobState"], "reason": f.get("Reason", ""), "exit": f.get("ExitCode", ""),
                    "restarts": f.get("Restarts", "0")}
            task = f.get("ArrayTaskId")
            for k in (_indices(task) if task else [None]):
                out[(str(f.get("ArrayJobId", jid)), k)] = info
    missing = [j for j in job_ids if not any(key[0] == str(j) for key in out)]
    out.update(_sacct_states(missing))
    return out


def _sacct_states(job_ids: list[str]) -> dict[tuple[str, int | None], dict[str, str]]:
    """The same from sacct, for jobs scontrol forgot; nothing where accounting is disabled."""
    out: dict[tuple[str, int | None], dict[str, str]] = {}
    if not job_ids or shutil.which("sacct") is None:
        return out
    try:
        res = subprocess.run(["sacct", "-n", "-P", "-X", "-o", "JobID,State,ExitCode", "-j", ",".join(job_ids)],
                             capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return out
    if res.returncode != 0:
        return out
    for line in res.stdout.splitlines():
        parts = line.split("|")
        if len(parts) < 3:
            continue
        jid, _, idx = parts[0].partition("_")
        state = parts[1].split()[0] if parts[1] else ""
        out[(jid, int(idx) if idx.isdigit() else None)] = {"state": state, "reason": "", "exit": parts[2],
                                                           "restarts": "0"}
    return out


def job_ids(sub: dict) -> list[str]:
    ids = [str(s["job_id"]) for s in sub.get("stages", [])]
    return ids


def active(sub: dict) -> list[str]:
    """The ids of the submission's jobs that are still queued or running."""
    states = slurm_states(job_ids(sub))
    return sorted({f"{j}" + (f"_{k}" if k is not None else "") for (j, k), v in states.items()
                   if v["state"] in ACTIVE})


def last_line(path: Path, skip_wrapper: bool = True, about: str | None = None) -> str | None:
    """The last non-empty line of a log (its last 64 KiB), skipping the member script's own lines;
    with `about`, the last line that names it (a task id), else the last line."""
    try:
        with open(path, "rb") as fh:
            fh.seek(0, 2)
            fh.seek(max(0, fh.tell() - 65536))
            text = fh.read().decode("utf-8", errors="replace")
    except OSError:
        return None
    lines = [ln.strip() for ln in text.splitlines()]
    lines = [ln for ln in lines if ln and not (skip_wrapper and ln.startswith(WRAPPER_PREFIX))]
    if about is not None:
        named = [ln for ln in lines if about in ln]
        lines = named or lines
    return lines[-1][:500] if lines else None


def member_logs(layout: Layout, sub: dict) -> dict[tuple[str, int], Path]:
    """(stage, member index 0..n-1) -> its log file."""
    logs = layout.root / "slurm" / "logs"
    out = {}
    for s in sub.get("stages", []):
        for k in s.get("indices") or [0]:
            out[(s["name"], k)] = logs / f"{s['file']}-{k}.log"
    return out


def failure_files(layout: Layout) -> dict[tuple[str, int], dict]:
    """(stage file name, member index) -> what the member script recorded when it gave up."""
    out = {}
    for f in sorted((layout.root / "slurm" / "failed").glob("*.json")):
        try:
            rec = json.loads(f.read_text(encoding="utf-8"))
            out[(str(rec["stage"]), int(rec["index"]))] = rec
        except (OSError, ValueError, KeyError, TypeError):
            continue
    return out


def member_failures(job: Any, layout: Layout) -> dict[str, str]:
    """Task id -> why, for tasks of members that died without recording the task's own error
    (killed, out of memory, node failure): 'member 2/4 (stage model:0) exited 137: <last log line>;
    log: <path>'."""
    sub = read_submission(layout)
    if sub is None:
        return {}
    from flowcore.batch.planning import shard_assignment

    n = int(sub.get("members", 1))
    assign = shard_assignment(job, n)
    out: dict[str, str] = {}
    for (stage, k), rec in failure_files(layout).items():
        log = Path(rec.get("log", ""))
        why = (f"member {k + 1}/{n} (stage {rec.get('stage_name', stage)}) exited {rec.get('exit')}: "
               f"{last_line(log) or 'no output'}; log: {log}")
        for tid, s in assign.items():
            if s == k + 1:
                out.setdefault(tid, why)
    return out
