"""Load test of `flowreel study serve`: many scripted participants finish their sets at once over
loopback; every acknowledged answer must be in the database once.

    python benchmarks/study_load.py                        # 200 participants (~1 min on 2 busy cores)
    python benchmarks/study_load.py --participants 400 --kill-at 0.5   # kill -9 the server mid-load

What it does: builds the study of jobs/user-study.yaml with flat-colour stand-in clips (the job's
real plan and pages; an equivalent inline job without ../shared/data), starts the server in a
subprocess on a free 127.0.0.1 port (`--rate 0`: every simulated participant shares the loopback
address, so the per-address limits would only measure themselves), and runs one thread per
participant, all at once: arrive, read the set page, answer every trial (retrying on errors, as
the pages do), finish. With --kill-at F the server is killed with SIGKILL once a fraction F of the
answers are acknowledged, and restarted on the same database; the participants carry on.

Prints answers sent (requests, retries included), acknowledged, stored, lost and duplicated,
throughput and p50/p95/p99 latency of the answer requests, and the baseline in the same run: the same
number of one-answer transactions straight into StudyDB (no HTTP), so the ratio shows what HTTP,
validation and the thread pool cost on this machine. Stops by itself (--timeout).
"""

from __future__ import annotations

import argparse
import os
import random
import shutil
import signal
import sqlite3
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from flowcore.batch import study as S  # noqa: E402
from flowcore.batch.study_server_client import (Outcome, build_stand_in_study, free_port, run_participant,  # noqa: E402
                                                start_server)
from flowcore.batch.study_server_db import StudyDB  # noqa: E402

DATA = REPO.parent / "shared" / "data"
INLINE_JOB = """
name: load
tasks:
  - {id: s1, kind: import, source: m.bvh, prompt: a person walks, method: source}
  - {id: s2, kind: import, source: m.bvh, prompt: a person waves, method: source}
  - {id: o1, kind: import, source: m.bvh, method: ours}
  - {id: o2, kind: import, source: m.bvh, method: ours}
  - {id: r1, kind: import, source: m.bvh, method: regenerate}
  - {id: r2, kind: import, source: m.bvh, method: regenerate}
study:
  id: edit-study
  sets: 3
  items:
    - {source: s1, a: o1, b: r1}
    - {source: s2, a: r2, b: o2}
"""


def make_chooser(key: dict, seed: int):
    """Random preferences (seeded per participant) that pass the attention checks."""
    trials, _ = S.key_trials(key)

    def chooser(p: int):
        rng = random.Random(seed * 100_003 + p)
        pref = {}

        def choose(s: int, tid: str, c: str) -> str:
            t = trials[tid]
            if t["kind"] == "obvious":
                return t["expected"]
            item = t["item"] if t["kind"] == "item" else trials[t["repeat_of"]]["item"]
            m = pref.setdefault((item, c), rng.choice([t["left"]["method"], t["right"]["method"]]))
            return "A" if t["left"]["method"] == m else "B"

        return choose

    return chooser


def baseline_tx_per_s(n: int, criteria: list[str], folder: Path) -> float:
    """One-answer transactions per second straight into StudyDB (the same durability settings)."""
    db = StudyDB(folder / "baseline.sqlite", "sbaseline000")
    p, _ = db.arrive("link", None, {}, 1, "b" * 24)
    t0 = time.perf_counter()
    for k in range(n):
        db.record(p.id, f"t{k:012d}", {c: "A" for c in criteria}, 1000)
    dt = time.perf_counter() - t0
    db.close()
    return n / dt


def pct(values: list[float], q: float) -> float:
    v = sorted(values)
    return v[min(len(v) - 1, int(round(q / 100 * (len(v) - 1))))] if v else float("nan")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--participants", type=int, default=200)
    ap.add_argument("--kill-at", type=float, default=None, help="kill -9 the server at this fraction of answers")
    ap.add_argument("--timeout", type=float, default=300.0, help="give up after this many seconds")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep", action="store_true", help="keep the temporary study, database and server log")
    args = ap.parse_args(argv)

    work = Path(tempfile.mkdtemp(prefix="study-load-"))
    try:
        return run(args, work)
    finally:
        if args.keep:
            print(f"kept {work}")
        else:
            shutil.rmtree(work, ignore_errors=True)


def run(args: argparse.Namespace, work: Path) -> int:
    if (DATA / "bandai2" / "data").is_dir():
        job, data_root = REPO / "jobs" / "user-study.yaml", DATA
    else:
        (work / "m.bvh").write_text("HIERARCHY\n")
        (work / "load.yaml").write_text(INLINE_JOB)
        job, data_root = work / "load.yaml", None
    _, pkg = build_stand_in_study(job, work / "study", platform={"name": "link"}, data_root=data_root)
    key = S.load_key(pkg.key_path)
    criteria = [c["id"] for c in key["criteria"]]
    db_path = work / "answers.sqlite"
    port = free_port()
    log = work / "server.log"
    proc = start_server(work / "study", db_path, port, ("--rate", "0"), log=log)
    per_set = [len(s["trials"]) for s in key["sets"]]
    expected = sum(per_set[k % len(per_set)] for k in range(args.participants)) * len(criteria)  # balanced sets
    print(f"study {key['study']} from {job.name}: {len(per_set)} sets of {per_set} trials, "
          f"{len(criteria)} criteria; {args.participants} participants, server pid {proc.pid} on port {port}")

    outs = [Outcome() for _ in range(args.participants)]
    errors: list[str] = []
    chooser = make_chooser(key, args.seed)

    def worker(k: int) -> None:
        try:
            run_participant("127.0.0.1", port, key["token"], {"pid": f"load{k:04d}"}, chooser(k),
                            timeout_s=args.timeout, out=outs[k])
        except Exception as exc:  # noqa: BLE001 - counted and printed
            errors.append(f"participant {k}: {exc}")

    threads = [threading.Thread(target=worker, args=(k,), daemon=True) for k in range(args.participants)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    killed = None
    deadline = time.monotonic() + args.timeout
    try:
        if args.kill_at is not None:
            while sum(len(o.acked) for o in outs) < args.kill_at * expected and time.monotonic() < deadline:
                time.sleep(0.002)
            killed = sum(len(o.acked) for o in outs)
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(10)
            t_kill = time.perf_counter()
            proc = start_server(work / "study", db_path, port, ("--rate", "0"), log=log)
            print(f"kill -9 after {killed} acknowledged answers; restarted in {time.perf_counter() - t_kill:.2f} s")
        for t in threads:
            t.join(max(0.0, deadline - time.monotonic()))
    finally:
        wall = time.perf_counter() - t0
        proc.terminate()
        try:
            proc.wait(10)
        except Exception:  # noqa: BLE001
            proc.kill()
    unfinished = sum(t.is_alive() for t in threads)

    con = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True)
    stored_rows = con.execute("SELECT p.platform_id, a.trial, a.criterion, a.choice FROM answers a "
                              "JOIN participants p ON p.id = a.participant").fetchall()
    completed = con.execute("SELECT COUNT(*) FROM participants WHERE status = 'completed'").fetchone()[0]
    sets = dict(con.execute("SELECT set_no, COUNT(*) FROM participants GROUP BY set_no").fetchall())
    con.close()
    acked = {(f"load{k:04d}", *a) for k, o in enumerate(outs) for a in o.acked}
    stored = set(stored_rows)
    lat = [x for o in outs for x in o.latencies]
    requests = sum(len(o.latencies) for o in outs)
    retries = sum(o.retries for o in outs)
    n_ack = sum(len(o.acked) for o in outs)
    base = baseline_tx_per_s(max(50, min(300, requests)), criteria, work)
    print(f"participants finished: {completed} of {args.participants} (per set: {sets}); "
          f"errors {len(errors)}, still running at the deadline {unfinished}")
    print(f"answers: sent {requests + retries} requests ({retries} retries), acknowledged {n_ack} "
          f"(expected {expected}), stored {len(stored_rows)}, lost {len(acked - stored)}, "
          f"duplicated {len(stored_rows) - len(stored)}")
    print(f"throughput: {requests / wall:.0f} answer requests/s over {wall:.1f} s wall "
          f"(all requests incl. session/page/finish: {(requests + 3 * args.participants) / wall:.0f}/s)")
    print(f"answer latency: p50 {pct(lat, 50) * 1000:.0f} ms, p95 {pct(lat, 95) * 1000:.0f} ms, "
          f"p99 {pct(lat, 99) * 1000:.0f} ms "
          f"(retries included in the time)")
    print(f"baseline (same run): {base:.0f} one-answer transactions/s straight into SQLite (synchronous=FULL); "
          f"HTTP answer throughput / baseline = {requests / wall / base:.2f}")
    for e in errors[:5]:
        print("  " + e)
    ok = not errors and not unfinished and not (acked - stored) and len(stored_rows) == len(stored)
    print("OK: no answer lost or duplicated" if ok else "FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
