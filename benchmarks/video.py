"""What the supplementary video costs: the demo job's video built from cold, from a warm task cache,
from a warm section cache, and after a one-caption change, in one run (issue 27).

Steps, all on one fresh output root (a temporary folder), each a `flowreel` subprocess:

  cold      flowreel run JOB            tasks, renders, pages, then the video (every section encoded)
  warm      flowreel video JOB          the task cache warm, the video's section cache removed first
                                        (every section encoded again from the cached clips)
  cached    flowreel video JOB          nothing changed: no section encoded, the file re-assembled
  caption   flowreel video JOB'         JOB with one section's caption changed: that section encoded,
                                        the others reused (counted from the video's record, not timed)

Printed per step: wall seconds, CPU seconds of the step's processes (getrusage of children), the
video record's `encoded` / `reused` section counts and its encode seconds, and each wall as a
ratio to the cold build. The job is copied into the temporary folder (its `assets/` paths made
absolute) so that the changed-caption copy differs from it in that one caption only.

    python benchmarks/video.py                         # the demo job, ~2-4 min on 2 cores
    python benchmarks/video.py --json out/bench_video.json

The load average is printed; numbers of one invocation are comparable, runs on other days are not.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _flowreel() -> list[str]:
    exe = Path(sys.executable).parent / "flowreel"
    return [str(exe)] if exe.is_file() else [sys.executable, "-m", "flowcore.cli.main"]


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def step(name: str, args: list[str], env: dict) -> dict:
    """Run one flowreel command; wall and CPU seconds, and its stderr tail when it fails."""
    c0, t0 = _children_cpu(), time.perf_counter()
    p = subprocess.run(_flowreel() + args, env=env, cwd=REPO, capture_output=True, text=True)
    wall, cpu = time.perf_counter() - t0, _children_cpu() - c0
    if p.returncode != 0:
        raise SystemExit(f"video benchmark: step {name} failed (rc {p.returncode}):\n{p.stderr[-3000:]}")
    return {"step": name, "wall_s": round(wall, 2), "cpu_s": round(cpu, 2)}


def video_record(out_root: Path, job_name: str, video_id: str) -> dict:
    return json.loads((out_root / job_name / "videos" / f"{video_id}.json").read_text(encoding="utf-8"))


def copy_job(job: Path, dest: Path, caption_suffix: str | None = None) -> Path:
    """The job's text with its relative `assets/` paths made absolute; with `caption_suffix`, the
    first `caption:` of its videos gets that suffix (the only difference)."""
    text = job.read_text(encoding="utf-8")
    text = re.sub(r"(source:\s*)assets/", lambda m: m.group(1) + str(job.parent / "assets") + "/", text)
    if caption_suffix is not None:
        head, sep, tail = text.partition("videos:")
        m = re.search(r'caption:\s*"([^"]*)"', tail)
        if not sep or m is None:
            raise SystemExit(f"video benchmark: {job} has no quoted caption in its videos: list")
        tail = tail[:m.start(1)] + m.group(1) + caption_suffix + tail[m.end(1):]
        text = head + sep + tail
    dest.write_text(text, encoding="utf-8")
    return dest


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--job", type=Path, default=REPO / "jobs" / "demo.yaml", help="job file (default: jobs/demo.yaml)")
    ap.add_argument("--video", default=None, help="video id of the job (default: its first)")
    ap.add_argument("--json", type=Path, default=None, help="also write the results as JSON here")
    ap.add_argument("--keep", type=Path, default=None, help="use this output root and keep it (default: a temp folder)")
    args = ap.parse_args(argv)

    sys.path.insert(0, str(REPO))
    import yaml

    spec = yaml.safe_load(args.job.read_text(encoding="utf-8"))
    job_name, vids = spec["name"], [v["id"] for v in spec.get("videos") or []]
    if not vids:
        raise SystemExit(f"video benchmark: {args.job} has no videos:")
    vid = args.video or vids[0]
    env = dict(os.environ, HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1")
    print(f"job: {args.job.name} (video {vid}); cpus: {os.cpu_count()}; load average before: "
          f"{os.getloadavg()[0]:.2f}", flush=True)
    tmp = Path(tempfile.mkdtemp(prefix="flowreel-bench-video-"))
    out_root = args.keep or (tmp / "out")
    try:
        job = copy_job(args.job, tmp / args.job.name)
        changed = copy_job(args.job, tmp / ("caption-" + args.job.name), caption_suffix=" (changed)")
        common = ["--out-root", str(out_root)]
        rows = []
        r = step("cold", ["run", str(job), *common], env)
        rows.append({**r, **_counts(video_record(out_root, job_name, vid))})
        shutil.rmtree(out_root / job_name / "videos")
        r = step("warm", ["video", str(job), "--only", vid, *common], env)
        rows.append({**r, **_counts(video_record(out_root, job_name, vid))})
        r = step("cached", ["video", str(job), "--only", vid, *common], env)
        rows.append({**r, **_counts(video_record(out_root, job_name, vid))})
        r = step("caption", ["video", str(changed), "--only", vid, *common], env)
        rows.append({**r, **_counts(video_record(out_root, job_name, vid))})
    finally:
        if args.keep is None:
            shutil.rmtree(tmp, ignore_errors=True)
    cold = rows[0]["wall_s"]
    print(f"\n{'step':8} {'wall s':>8} {'cpu s':>8} {'encoded':>8} {'reused':>7} {'encode s':>9} {'wall / cold':>12}")
    for r in rows:
        print(f"{r['step']:8} {r['wall_s']:8.2f} {r['cpu_s']:8.2f} {r['encoded']:8d} {r['reused']:7d} "
              f"{r['encode_s']:9.2f} {r['wall_s'] / cold:12.3f}")
    warm = rows[1]["wall_s"]
    print(f"\none-caption change: {rows[3]['encoded']} section(s) encoded, x{warm / max(rows[3]['wall_s'], 1e-9):.2f} "
          f"faster than the warm-task build, x{cold / max(rows[3]['wall_s'], 1e-9):.2f} than cold; "
          f"load average after: {os.getloadavg()[0]:.2f}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"job": str(args.job), "video": vid, "steps": rows,
                                         "load_after": os.getloadavg()}, indent=1))
        print(f"wrote {args.json}")
    return 0


def _counts(rec: dict) -> dict:
    return {"encoded": int(rec.get("encoded", 0)), "reused": int(rec.get("reused", 0)),
            "encode_s": float(rec.get("encode_s", 0.0)), "mb": rec.get("mb"), "seconds": rec.get("seconds")}


if __name__ == "__main__":
    sys.exit(main())
