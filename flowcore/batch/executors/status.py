"""The status of a job's tasks and cluster members (`flowreel status`), as a JSON-able dict:
tasks by state (done, running, queued, failed, blocked, missing), each failure with its error, the
file it is in and the member log's last line, and the Slurm jobs of the last submission."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from flowcore.batch.executors.state import (ACTIVE, failure_files, job_ids, last_line, member_logs,
                                            read_submission, slurm_states)
from flowcore.batch.layout import Layout

RUNNING = {"RUNNING", "COMPLETING", "CONFIGURING", "SIGNALING", "STAGE_OUT"}


def job_status(job: Any, out_root: str | Path) -> dict[str, Any]:
    """See the module docstring."""
    from flowcore.batch.planning import shard_assignment
    from flowcore.batch.runner import Runner, default_executor

    runner = Runner(job, out_root, default_executor())
    layout: Layout = runner.layout
    records = runner.survey()
    sub = read_submission(layout)
    states = slurm_states(job_ids(sub)) if sub else {}
    assign = shard_assignment(job, int(sub["members"])) if sub else {}
    logs = member_logs(layout, sub) if sub else {}
    tasks: dict[str, dict[str, Any]] = {}
    for tid, rec in records.items():
        state = "done" if rec.status == "cached" else rec.status
        info: dict[str, Any] = {"state": state}
        if sub and state in ("missing", "blocked"):
            state = _queue_state(sub, states, assign[tid] - 1, runner.depth[tid], rec.error) or state
            info["state"] = state
        if state == "failed":
            info["error"] = rec.error
            err = layout.error_txt(tid)
            if err.is_file():
                info["file"] = str(err)
            if sub:
                part = f"model:{runner.depth[tid]}" if "render" not in (rec.error or "") else "render"
                stage = next((s["name"] for s in sub["stages"] if part in s["name"].split("+")), part)
                log = logs.get((stage, assign[tid] - 1))
                if log is not None and log.is_file():
                    info["log"], info["last_line"] = str(log), last_line(log, about=tid)
        elif rec.error and state != "done":
            info["why"] = rec.error
        tasks[tid] = info
    members = []
    for (stage, k), f in sorted(failure_files(layout).items()):
        log = Path(f.get("log", ""))
        members.append({"stage": f.get("stage_name", stage), "member": k + 1, "exit": f.get("exit"),
                        "job": f.get("job"), "log": str(log), "last_line": last_line(log)})
    counts: dict[str, int] = {}
    for v in tasks.values():
        counts[v["state"]] = counts.get(v["state"], 0) + 1
    jobs = []
    for s in (sub or {}).get("stages", []):
        c: dict[str, int] = {}
        for (j, _), v in states.items():
            if j == str(s["job_id"]):
                c[v["state"].lower()] = c.get(v["state"].lower(), 0) + 1
        jobs.append({"stage": s["name"], "job_id": s["job_id"], "states": c})
    return {"job": job.name, "out_dir": str(layout.root), "counts": counts, "tasks": tasks,
            "failed_members": members, "slurm": {"submitted": sub.get("submitted"), "members": sub.get("members"),
                                                 "jobs": jobs} if sub else None}


def _queue_state(sub: dict, states: dict, k: int, depth: int, why: str | None) -> str | None:
    """'running' / 'queued' when the member that makes this task (its model stage, else render), or
    one before it, is in Slurm's queue; None when Slurm has nothing for it."""
    want = "render" if why == "not rendered yet" else f"model:{depth}"
    for s in sub.get("stages", []):
        if s["name"] == "pages":
            continue
        mine = want in s["name"].split("+")  # the stage, or the fused stages, that make it
        v = states.get((str(s["job_id"]), k))
        if v is None or v["state"] not in ACTIVE:
            if mine:
                return None
            continue
        if mine:
            return "running" if v["state"] in RUNNING else "queued"
        return "queued"  # an earlier stage of its member is still to finish
    return None


def status_lines(st: dict[str, Any]) -> list[str]:
    """The text `flowreel status` prints."""
    c = st["counts"]
    order = ("done", "running", "queued", "failed", "blocked", "missing")
    lines = [f"{st['job']}: {len(st['tasks'])} tasks: "
             + ", ".join(f"{c[k]} {k}" for k in order if c.get(k)) + f" ({st['out_dir']})"]
    if st["slurm"]:
        s = st["slurm"]
        lines.append(f"slurm: submitted {s['submitted']}, {s['members']} member(s) per stage: " + "; ".join(
            f"{j['stage']} {j['job_id']} (" + (", ".join(f"{v} {k}" for k, v in sorted(j["states"].items()))
                                              or "not in the queue") + ")" for j in s["jobs"]))
    for state in ("running", "queued"):
        ids = [t for t, v in st["tasks"].items() if v["state"] == state]
        if ids:
            lines.append(f"{state}: " + ", ".join(ids[:20]) + (f" ... ({len(ids)})" if len(ids) > 20 else ""))
    failed = [(t, v) for t, v in st["tasks"].items() if v["state"] == "failed"]
    if failed or st["failed_members"]:
        lines.append("failed:")
    for t, v in failed:
        lines.append(f"  {t}: {v.get('error')}" + (f" [{v['file']}]" if v.get("file") else ""))
        if v.get("log"):
            lines.append(f"    log {v['log']}: {v.get('last_line')}")
    for m in st["failed_members"]:
        lines.append(f"  member {m['member']} of stage {m['stage']} (Slurm job {m['job']}) exited {m['exit']}: "
                     f"{m['last_line']}")
        lines.append(f"    log {m['log']}")
    missing = [t for t, v in st["tasks"].items() if v["state"] in ("missing", "blocked")]
    if missing:
        lines.append("not made: " + ", ".join(missing[:20]) + (f" ... ({len(missing)})" if len(missing) > 20 else ""))
    return lines
