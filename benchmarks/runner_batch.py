"""Throughput of generate jobs (clips per second) for 1, 8 and 64 tasks: one job with batched
tasks (`--batch 8`), the same job one task at a time (`--batch 1`), and single-task runs (one
`flowreel run` process per clip, what a script calling the tool per prompt gets).

    python benchmarks/runner_batch.py                       # 1, 8, 64 tasks, videos on (~10 min)
    python benchmarks/runner_batch.py --sizes 8 --no-video --json out/bench_runner.json

Every job uses the job defaults (flowcore.base.defaults: sampler, post-processing) and the job render
defaults (videos + posters) unless --no-video; prompts cycle through 8 phrasings, seed = task index.
Single-task runs are measured on min(N, --single-max) runs and their rate is taken as the rate of N
(each run is independent). `flowreel run` is started as a user would start it (a fresh process,
--jobs as given). The load average is printed: compare rows of one run.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
PROMPTS = ["a person walks forward happily", "a person runs forward", "a person jumps in place",
           "a person walks forward and turns left", "a person dances", "a person walks forward sadly",
           "a person kicks with the right leg", "a person waves with the right hand"]


def write_job(path: Path, name: str, n: int, video: bool, first: int = 0) -> None:
    tasks = [{"id": f"g{i}", "kind": "generate", "prompt": PROMPTS[i % len(PROMPTS)], "seed": i}
             for i in range(first, first + n)]
    job = {"version": 1, "name": name, "tasks": tasks}
    if not video:
        job["defaults"] = {"render": {"video": False}}
    path.write_text(yaml.safe_dump(job, sort_keys=False))


def run_job(job: Path, out_root: Path, env: dict, extra: list[str]) -> float:
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "flowcore", "run", str(job), "--out-root", str(out_root), "--no-pages",
                        *extra], env=env, capture_output=True, text=True, cwd=REPO)
    if r.returncode != 0:
        raise SystemExit(f"flowreel run {job} failed: {r.stderr[-1500:]}")
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="1,8,64")
    ap.add_argument("--single-max", type=int, default=8, help="single-task runs actually measured per size")
    ap.add_argument("--jobs", type=int, default=None, help="render workers (default: flowreel run's default)")
    ap.add_argument("--no-video", action="store_true")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    sys.path.insert(0, str(REPO))
    from flowcore.base.defaults import BATCH_TASKS, GENERATE

    extra = [] if args.jobs is None else ["--jobs", str(args.jobs)]
    video = not args.no_video
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        env = dict(os.environ, FLOWREEL_CACHE_DIR=str(tmp / "cache"))
        warm = tmp / "warm.yaml"  # fill the prompt cache once: every row then starts alike
        write_job(warm, "warm", len(PROMPTS), video=False)
        run_job(warm, tmp / "out", env, extra + ["--batch", "1"])
        for n in [int(x) for x in args.sizes.split(",")]:
            row = {"tasks": n}
            for label, batch in (("batched", max(8, BATCH_TASKS)), ("one_at_a_time", 1)):
                job = tmp / f"{label}{n}.yaml"
                write_job(job, f"{label}{n}", n, video)
                row[f"{label}_s"] = run_job(job, tmp / "out", env, extra + ["--batch", str(batch)])
            k = min(n, args.single_max)
            single = 0.0
            for i in range(k):
                job = tmp / f"single{n}_{i}.yaml"
                write_job(job, f"single{n}_{i}", 1, video, first=i)
                single += run_job(job, tmp / "out", env, extra)
            row["single_runs_s"] = single * n / k
            row["single_runs_measured"] = k
            for key in ("batched", "one_at_a_time", "single_runs"):
                row[f"{key}_clips_per_s"] = n / row[f"{key}_s"]
            row["batched_vs_single_runs"] = row["single_runs_s"] / row["batched_s"]
            row["batched_vs_one_at_a_time"] = row["one_at_a_time_s"] / row["batched_s"]
            row["load"] = " ".join(f"{x:.2f}" for x in os.getloadavg())
            rows.append(row)
            print(json.dumps(row), flush=True)
    print(f"\nsampler {GENERATE.solver} x {GENERATE.steps}, batch {max(8, BATCH_TASKS)}, videos {'on' if video else 'off'}, "
          f"{os.cpu_count()} CPUs")
    print("| tasks | batched clips/s | one at a time clips/s | single-task runs clips/s | batched vs single runs "
          "| batched vs one at a time |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['tasks']} | {r['batched_clips_per_s']:.3f} | {r['one_at_a_time_clips_per_s']:.3f} | "
              f"{r['single_runs_clips_per_s']:.3f} | {r['batched_vs_single_runs']:.2f}x | "
              f"{r['batched_vs_one_at_a_time']:.2f}x |")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"rows": rows, "sampler": f"{GENERATE.solver} x {GENERATE.steps}",
                                               "batch": max(8, BATCH_TASKS), "video": video}, indent=1))


if __name__ == "__main__":
    main()
