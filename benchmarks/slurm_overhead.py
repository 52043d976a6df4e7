"""What running a job through Slurm costs over the local pool, and what it scales to on paper.

The same 32-task job (16 imports of mocap clips and 16 copy retargets of them, each task rendering a
small video, then the pages), run both ways from cold output folders, in `--repeat` rounds (the order
alternating, so a drift of the shared machine's load falls on both), medians reported:

  local   flowreel run JOB --executor local --jobs 2      (model phase in-process, 2 render workers)
  slurm   flowreel run JOB --executor slurm --wait         (members: 2, max_parallel: 2, cpus: 1 each,
                                                           stages model:0+model:1+render (one array:
                                                           they ask for the same resources), then the
                                                           pages merge with the node's 2 CPUs, as the
                                                           local run has for its pages)

on the one-node test cluster (bash scripts/cluster.sh up). Printed per round and as medians: both
walls, the executor's overhead per task ((slurm - local) / tasks) and as a share of the local wall
(goal: under 15 %), that share less Slurm's own queue latency (the stage before ended, or the
submission was made -> the first member started, from `scontrol show job`, 1 s resolution: the
scheduler's, not flowreel's), the member durations, one member's fixed start cost (a `flowreel run
--stage` on the made output: interpreter, imports, job load, cache survey) and the submitting run's
own time (client: its start, survey, sbatch calls and the --wait polling, i.e. the slurm wall outside
the Slurm jobs). From the median round, on paper, the wall on N nodes of 2 members each:
  T(N) = client + sum over stages (latency + start + (work - members * start) / (2N)) + pages.

    python benchmarks/slurm_overhead.py                 # 5 rounds, ~4 min on a quiet 2-core test machine
    python benchmarks/slurm_overhead.py --repeat 9 --json docs/results/bench_slurm.json

The load average is printed; rounds of one invocation are comparable, runs on other days are not.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
WALK = "${data_root}/bandai2/data/dataset-2_walk_normal_001.bvh.gz"


def job_text(n_imports: int, seconds: float, size: int) -> str:
    starts = ", ".join(str(round(k * (8.5 - seconds) / n_imports, 2)) for k in range(n_imports))
    return (f"name: bench-slurm\n"
            f"defaults: {{render: {{video: true, width: {size}, height: {size}, filmstrip: 0}}}}\n"
            "tasks:\n"
            f'  - {{id: w, kind: import, source: "{WALK}", prompt: walk, seconds: {seconds}, sweep: {{start: [{starts}]}}}}\n'
            "  - {id: c, kind: retarget, source: w, target_skeleton: tall, method: copy}\n"
            "comparisons:\n  - {id: all, rows: [[w], [c]]}\n"
            "executor: {kind: slurm, members: 2, max_parallel: 2, retries: 0, cpus: 1, stages: {pages: {cpus: 2}}}\n")


def flowreel(args: list[str], env: dict) -> float:
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "flowcore.cli.main", *args], env=env, capture_output=True, text=True,
                       cwd=REPO)
    if r.returncode != 0:
        raise SystemExit(f"flowreel {' '.join(args)} failed ({r.returncode}): {r.stdout[-800:]} {r.stderr[-1500:]}")
    return time.perf_counter() - t0


def slurm_times(job_id: str) -> list[dict]:
    """StartTime / EndTime of each member of a job (array or not), from `scontrol show job`."""
    r = subprocess.run(["scontrol", "show", "job", "-o", job_id], capture_output=True, text=True, timeout=30)
    out = []
    for line in r.stdout.splitlines():
        f = dict(re.findall(r"(\w+)=(\S*)", line))
        if "StartTime" in f and "EndTime" in f:
            out.append({"start": datetime.fromisoformat(f["StartTime"]).timestamp(),
                        "end": datetime.fromisoformat(f["EndTime"]).timestamp(),
                        "submit": datetime.fromisoformat(f["SubmitTime"]).timestamp()})
    return out


def one_round(args: argparse.Namespace, env: dict, slurm_first: bool) -> dict:
    """Both runs of the job from cold output folders (in the order given), their walls, the
    stages' Slurm times and one member's start cost."""
    n = 2 * args.imports
    with tempfile.TemporaryDirectory(prefix="bench-slurm-", dir=os.environ.get("TMPDIR", "/tmp")) as tmp:
        tmp = Path(tmp)
        jf = tmp / "bench.yaml"
        jf.write_text(job_text(args.imports, args.seconds, args.size))
        common = ["--data-root", args.data_root]
        load0 = os.getloadavg()
        runs = {"local": ["run", str(jf), "--out-root", str(tmp / "local"), "--executor", "local", "--jobs", "2",
                          *common],
                "slurm": ["run", str(jf), "--out-root", str(tmp / "slurm"), "--executor", "slurm", "--wait", *common]}
        walls = {k: flowreel(runs[k], env) for k in (("slurm", "local") if slurm_first else ("local", "slurm"))}
        load1 = os.getloadavg()
        sub = json.loads((tmp / "slurm" / "bench-slurm" / "slurm" / "submission.json").read_text())
        # one member's fixed cost: a stage run over a made slice (nothing left to do)
        start_cost = flowreel(["run", str(jf), "--out-root", str(tmp / "slurm"), "--executor", "local", "--stage",
                               sub["stages"][0]["name"], "--shard", "1/2", "--no-pages", "--jobs", "1", *common], env)
        a, b = tmp / "local" / "bench-slurm" / "tasks", tmp / "slurm" / "bench-slurm" / "tasks"
        same = all((a / t.name / f).read_bytes() == (b / t.name / f).read_bytes()
                   for t in a.iterdir() for f in ("motion.npz", "video.mp4"))
    stages, prev_end, first_submit = [], None, None
    for s in sub["stages"]:
        times = slurm_times(str(s["job_id"]))
        first = min(t["start"] for t in times)
        last = max(t["end"] for t in times)
        if first_submit is None:
            first_submit = min(t["submit"] for t in times)
        latency = first - (prev_end if prev_end is not None else first_submit)
        durs = [t["end"] - t["start"] for t in times]
        stages.append({"stage": s["name"], "members": len(times), "latency_s": latency, "member_s": durs,
                       "wall_s": last - first})
        prev_end = last
    local, slurm = walls["local"], walls["slurm"]
    overhead = slurm - local
    queue = sum(s["latency_s"] for s in stages)  # Slurm's own scheduling, not the executor's
    client = slurm - (prev_end - first_submit)  # the submitting flowreel run: start, survey, sbatch, --wait
    return {"tasks": n, "order": "slurm first" if slurm_first else "local first", "local_jobs2_s": local,
            "slurm_2members_s": slurm, "overhead_per_task_s": overhead / n, "overhead_vs_local": overhead / local,
            "queue_latency_s": queue, "overhead_less_queue_vs_local": (overhead - queue) / local,
            "member_start_s": start_cost, "client_s": client, "outputs_identical": same, "stages": stages,
            "load_before": load0, "load_after": load1}


def on_paper(row: dict) -> dict[int, float]:
    """The wall on N nodes of 2 members each: every stage pays its latency and one start, its
    work divided over 2N members; the pages and the submitting run stay serial."""
    paper = {}
    for nodes in (1, 2, 4, 8, 16):
        t = row["client_s"]
        for s in row["stages"]:
            if s["stage"] == "pages":
                t += s["latency_s"] + s["wall_s"]
                continue
            work = max(0.0, sum(s["member_s"]) - s["members"] * row["member_start_s"])
            t += s["latency_s"] + row["member_start_s"] + work / (2 * nodes)
        paper[nodes] = t
    return paper


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--imports", type=int, default=16, help="imports (the job has twice as many tasks)")
    ap.add_argument("--seconds", type=float, default=2.0, help="clip length")
    ap.add_argument("--size", type=int, default=160, help="video width and height")
    ap.add_argument("--repeat", type=int, default=5,
                    help="rounds, the order of the two runs alternating; medians are reported (default 5)")
    ap.add_argument("--data-root", default=os.environ.get("FLOWREEL_DATA_ROOT", str(REPO.parent / "shared" / "data")))
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    if shutil.which("sbatch") is None:
        raise SystemExit("no Slurm here: bash scripts/cluster.sh up")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    rounds = []
    for k in range(args.repeat):
        row = one_round(args, env, slurm_first=k % 2 == 1)
        rounds.append(row)
        print(f"round {k + 1}/{args.repeat} ({row['order']}, load {row['load_before'][0]:.2f}): local "
              f"{row['local_jobs2_s']:.1f} s, slurm {row['slurm_2members_s']:.1f} s: "
              f"{100 * row['overhead_vs_local']:+.1f} % ({100 * row['overhead_less_queue_vs_local']:+.1f} % without "
              f"Slurm's queue latency {row['queue_latency_s']:.0f} s); stages " + ", ".join(
                  f"{s['stage']} {s['latency_s']:.0f}+{s['wall_s']:.0f} s" for s in row["stages"])
              + f"; client {row['client_s']:.1f} s; identical: {row['outputs_identical']}", flush=True)
    med = lambda key: statistics.median(r[key] for r in rounds)  # noqa: E731
    mid = sorted(rounds, key=lambda r: r["overhead_vs_local"])[len(rounds) // 2]  # the median round, in detail
    summary = {"rounds": rounds, "median": {k: med(k) for k in ("local_jobs2_s", "slurm_2members_s",
                                                                "overhead_per_task_s", "overhead_vs_local",
                                                                "queue_latency_s", "overhead_less_queue_vs_local",
                                                                "member_start_s", "client_s")},
               "paper_wall_s_median_round": on_paper(mid), "cpus": os.cpu_count(),
               "all_outputs_identical": all(r["outputs_identical"] for r in rounds)}
    m = summary["median"]
    print(f"\n{mid['tasks']} tasks ({args.imports} imports + {args.imports} copy retargets, {args.seconds} s clips, "
          f"{args.size}x{args.size} videos), {os.cpu_count()} CPUs, {args.repeat} rounds; medians:")
    print(f"local --jobs 2: {m['local_jobs2_s']:.1f} s; slurm, 1 node, 2 members: {m['slurm_2members_s']:.1f} s; "
          f"outputs identical in every round: {summary['all_outputs_identical']}")
    print(f"executor overhead: {m['overhead_per_task_s']:+.2f} s per task = {100 * m['overhead_vs_local']:+.1f} % of "
          f"the local wall (goal: under 15 %); less Slurm's own queue latency ({m['queue_latency_s']:.0f} s): "
          f"{100 * m['overhead_less_queue_vs_local']:+.1f} %")
    print(f"a member's start (interpreter, imports, job, survey): {m['member_start_s']:.1f} s; the submitting run "
          f"(start, survey, sbatch, following the queue) outside the Slurm jobs: {m['client_s']:.1f} s")
    print("the median round:\n| stage | queue latency s | members | member s | stage wall s |")
    print("|---|---|---|---|---|")
    for s in mid["stages"]:
        print(f"| {s['stage']} | {s['latency_s']:.0f} | {s['members']} | "
              f"{', '.join(f'{d:.0f}' for d in s['member_s'])} | {s['wall_s']:.0f} |")
    print("on paper, N nodes x 2 members (members = 2N): " + ", ".join(
        f"N={k}: {v:.0f} s ({mid['local_jobs2_s'] / v:.1f}x local)" for k, v in summary["paper_wall_s_median_round"].items()))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
