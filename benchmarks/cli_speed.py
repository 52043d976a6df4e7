"""How long `flowreel generate` takes as a user runs it: start-up, a 4-s clip at the defaults, and
what the torch thread count does on this machine, idle and with one other busy process.

    python benchmarks/cli_speed.py                      # all sections, 3 repeats (~3 min on 2 cores)
    python benchmarks/cli_speed.py --repeats 5 --json out/bench_cli.json

Sections (wall seconds, median of --repeats, each a fresh `flowreel` process as a user starts it):
  help           `flowreel generate --help` (must not import torch)
  input error    `flowreel generate --prompt x --frames 1` (rejected before the model loads)
  first step     `flowreel generate ... --steps 1`: start-up (imports, model, prompt states) + one
                 model evaluation + decode + writing; with a cold prompt cache (text encoder loaded)
                 and a warm one (flowcore.model.textenc.user_text_encoder)
  defaults       `flowreel generate --prompt ... --seconds 4` at the defaults (flowcore.base.defaults)
  threads        model time of the same clip in-process at 1 and 2 torch threads, alone and beside one
                 busy process (a Python loop), the two orders interleaved
The load average of the machine is printed: it is shared, so compare rows of one run.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FLOWREEL = [sys.executable, "-m", "flowcore"]
PROMPT = "a person walks forward happily"


def timed(cmd: list[str], env: dict[str, str], ok_codes=(0,)) -> float:
    t0 = time.perf_counter()
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=REPO)
    dt = time.perf_counter() - t0
    if r.returncode not in ok_codes:
        raise SystemExit(f"{' '.join(cmd)} failed ({r.returncode}): {r.stderr[-800:]}")
    return dt


def median_of(n: int, fn) -> float:
    return statistics.median(fn() for _ in range(n))


def busy_process() -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def model_seconds(threads: int, repeats: int) -> float:
    """In a fresh process: median seconds of api.generate (4 s, defaults) at `threads` threads."""
    code = f"""
import statistics, time, torch
torch.set_num_threads({threads})
from flowcore.model import api
e = api.Engine.load()
api.generate(e, {PROMPT!r}, steps=1, solver="euler")
ts = []
for r in range({repeats}):
    t0 = time.perf_counter(); api.generate(e, {PROMPT!r}, seconds=4.0, seed=r); ts.append(time.perf_counter() - t0)
print(statistics.median(ts))
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, check=True)
    return float(r.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", default=None)
    ap.add_argument("--skip-threads", action="store_true")
    args = ap.parse_args()
    sys.path.insert(0, str(REPO))
    from flowcore.base.defaults import GENERATE, THREADS

    n = args.repeats
    res: dict[str, float | str | int] = {"cpus": os.cpu_count() or 0, "defaults": f"{GENERATE.solver} x {GENERATE.steps}",
                                         "threads_default": THREADS}
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, FLOWREEL_CACHE_DIR=str(Path(tmp) / "cache"))
        out = str(Path(tmp) / "out")
        gen = FLOWREEL + ["generate", "--prompt", PROMPT, "--out", out]
        res["help_s"] = median_of(n, lambda: timed(FLOWREEL + ["generate", "--help"], env))
        res["input_error_s"] = median_of(n, lambda: timed(gen + ["--frames", "1"], env, ok_codes=(2,)))

        def cold() -> float:
            subprocess.run(["rm", "-rf", env["FLOWREEL_CACHE_DIR"]], check=True)
            return timed(gen + ["--steps", "1"], env)

        res["first_step_cold_prompt_s"] = median_of(n, cold)
        res["first_step_warm_prompt_s"] = median_of(n, lambda: timed(gen + ["--steps", "1"], env))
        res["defaults_4s_clip_s"] = median_of(n, lambda: timed(gen + ["--seconds", "4"], env))
    res["load_after_cli"] = " ".join(f"{x:.2f}" for x in os.getloadavg())
    if not args.skip_threads:
        for label, with_busy in (("idle", False), ("busy", True)):
            p = busy_process() if with_busy else None
            try:
                for th in (1, 2):
                    res[f"model_s_{th}thread_{label}"] = model_seconds(th, n)
            finally:
                if p is not None:
                    p.kill()
    res["load_end"] = " ".join(f"{x:.2f}" for x in os.getloadavg())
    w = max(len(k) for k in res)
    for k, v in res.items():
        print(f"{k:<{w}}  {v:.3f}" if isinstance(v, float) else f"{k:<{w}}  {v}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
