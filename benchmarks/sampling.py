"""Sampling benchmark: time to generate one 4-second clip (30 fps, 120 frames) with the flow model.

    python benchmarks/sampling.py                         # default + paper config, CPU, quick set
    python benchmarks/sampling.py --configs default --full --json out/bench_sampling.json
    python benchmarks/sampling.py --device cuda           # on a GPU machine

What is measured, per model config (random weights: speed does not depend on training):
  eval          one guided evaluation = one batched forward of all CFG branches for one clip
                (paper weights w_text 2, w_skel 1 need 2 branches, since v0 has weight 1 - w_skel = 0;
                a general setting needs 3); median of several runs
  batched/sep   the 3-branch evaluation as ONE forward of 3 rows vs three forwards of 1 row (ratio)
  clip          flowcore.model.flow.sample() end to end for RK4 and Euler at several step counts
                (with --full every cell is measured; otherwise the long paper-config cells are
                estimated as evaluations x eval time and marked "est")
  FLOPs         model FLOPs of one evaluation counted with torch.utils.flop_counter.FlopCounterMode
                (on a copy using the explicit matmul attention, because the CPU SDPA kernel is not
                counted), divided by eval time -> achieved FLOP/s, against the machine's fp32 matmul
                FLOP/s measured in the same run (2048^3 torch.matmul).
Text conditioning uses random token states (L = 24); the MiniLM encoder adds ~10 ms per prompt,
measured once at the end when the package is installed. The CPU load of other processes is printed
because the machine may be shared.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import torch
from torch.utils.flop_counter import FlopCounterMode

from flowcore.model.flow import Condition, cfg_velocity, model_evaluations, sample
from flowcore.model.transformer import FlowTransformer, make_config

FRAMES = 120  # 4 s at 30 fps


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


CPU_TIMES: dict[int, float] = {}  # id(fn) -> median process CPU seconds of the last timed() call


def timed(fn, device: torch.device, reps: int, warmup: int = 1) -> float:
    """Median wall time of fn() in seconds (the median process CPU time goes to CPU_TIMES)."""
    for _ in range(warmup):
        fn()
    sync(device)
    ts, cs = [], []
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        sync(device)
        ts.append(time.perf_counter() - t0)
        cs.append(time.process_time() - c0)
    CPU_TIMES[id(fn)] = statistics.median(cs)
    return statistics.median(ts)


def timed_cpu(fn, device: torch.device, reps: int) -> tuple[float, float]:
    """(median wall s, median process CPU s). On a shared machine with 1 thread the CPU time is the
    better estimate of the quiet-machine wall time."""
    wall = timed(fn, device, reps)
    return wall, CPU_TIMES.pop(id(fn))


def matmul_flops(device: torch.device, n: int = 2048) -> tuple[float, float]:
    """fp32 matmul throughput: (FLOP per wall second, FLOP per process-CPU second)."""
    a = torch.randn(n, n, device=device)
    b = torch.randn(n, n, device=device)
    wall, cpu = timed_cpu(lambda: a @ b, device, reps=5 if device.type == "cpu" else 50)
    flop = 2 * n ** 3
    return flop / wall, (flop / cpu if device.type == "cpu" else flop / wall)


def condition(cfg, device: torch.device, L: int = 24) -> Condition:
    g = torch.Generator().manual_seed(0)
    return Condition(torch.randn(1, L, cfg.d_text, generator=g), torch.ones(1, L, dtype=torch.bool),
                     torch.randn(1, cfg.d_skel, generator=g)).to(device)


def count_flops(cfg, cond: Condition, device: torch.device, w_text: float, w_skel: float) -> int:
    ref = FlowTransformer(dataclasses.replace(cfg, joint_attn_impl="matmul", frame_attn_impl="matmul")).to(device).eval()
    x = torch.randn(1, FRAMES, cfg.d_feature, device=device)
    tau = torch.full((1,), 0.5, device=device)
    with torch.inference_mode(), FlopCounterMode(display=False) as fc:
        cfg_velocity(ref, x, tau, cond, w_text, w_skel)
    return int(fc.get_total_flops())


def bench_config(name: str, device: torch.device, peak: tuple[float, float], full: bool, rk4_steps, euler_steps,
                 budget_s: float) -> list[dict]:
    """peak = (matmul FLOP per wall second, per CPU second); utilisation is reported against both:
    wall (what a user sees) and CPU (robust on a shared machine: FLOP per CPU second of the model vs
    of a big matmul)."""
    cfg = make_config(name)
    torch.manual_seed(0)
    model = FlowTransformer(cfg).to(device).eval()
    n_params = model.num_params()
    cond = condition(cfg, device)
    x = torch.randn(1, FRAMES, cfg.d_feature, device=device)
    tau = torch.full((1,), 0.5, device=device)
    reps = 5 if device.type == "cpu" else 20
    rows: list[dict] = []

    with torch.inference_mode():
        t_eval2, c_eval2 = timed_cpu(lambda: cfg_velocity(model, x, tau, cond, 2.0, 1.0), device, reps)  # 2 branches
        t_b3, c_b3 = timed_cpu(lambda: cfg_velocity(model, x, tau, cond, 2.0, 0.5), device, reps)  # 3 rows, 1 forward
        t_s3, c_s3 = timed_cpu(lambda: cfg_velocity(model, x, tau, cond, 2.0, 0.5, batched=False), device, reps)
    flops2 = count_flops(cfg, cond, device, 2.0, 1.0)
    flops3 = count_flops(cfg, cond, device, 2.0, 0.5)
    base = dict(config=name, params_M=round(n_params / 1e6, 2), layers=cfg.n_layers, D_h=cfg.d_hidden,
                J=cfg.n_joints, adaln=cfg.adaln)
    rows.append(dict(base, kind="eval", branches=2, seconds=t_eval2, cpu_seconds=c_eval2, gflop=flops2 / 1e9,
                     gflops_per_s=flops2 / t_eval2 / 1e9, utilisation=flops2 / t_eval2 / peak[0],
                     utilisation_cpu=flops2 / c_eval2 / peak[1]))
    rows.append(dict(base, kind="eval", branches=3, seconds=t_b3, cpu_seconds=c_b3, gflop=flops3 / 1e9,
                     gflops_per_s=flops3 / t_b3 / 1e9, utilisation=flops3 / t_b3 / peak[0],
                     utilisation_cpu=flops3 / c_b3 / peak[1],
                     separate_seconds=t_s3, separate_cpu_seconds=c_s3, separate_over_batched=t_s3 / t_b3,
                     separate_over_batched_cpu=c_s3 / c_b3))
    for solver, steps_list in (("rk4", rk4_steps), ("euler", euler_steps)):
        for steps in steps_list:
            n_eval = model_evaluations(solver, steps)
            est = n_eval * t_eval2
            cpu = n_eval * c_eval2
            if full or est <= budget_s:
                t0, c0 = time.perf_counter(), time.process_time()
                sample(model, cond, FRAMES, solver=solver, steps=steps, w_text=2.0, w_skel=1.0, seed=0)
                sync(device)
                secs, cpu, how = time.perf_counter() - t0, time.process_time() - c0, "measured"
            else:
                secs, how = est, "est"
            rows.append(dict(base, kind="clip", solver=solver, steps=steps, evals=n_eval, seconds=secs,
                             cpu_seconds=cpu, how=how,
                             gflops_per_s=n_eval * flops2 / secs / 1e9, utilisation=n_eval * flops2 / secs / peak[0],
                             utilisation_cpu=n_eval * flops2 / cpu / peak[1]))
    return rows


def load_avg() -> str:
    try:
        return " ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:
        return "?"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--configs", nargs="+", default=["default", "paper"], help="model presets (flowcore.model.transformer.PRESETS)")
    ap.add_argument("--rk4-steps", nargs="+", type=int, default=[10, 25, 50, 100])
    ap.add_argument("--euler-steps", nargs="+", type=int, default=[25, 50, 100])
    ap.add_argument("--full", action="store_true", help="measure every clip cell end to end (no estimates)")
    ap.add_argument("--budget", type=float, default=30.0, help="measure a clip cell only if its estimate is below this (s)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    ap.add_argument("--json", type=Path, default=None, help="write all rows as JSON here")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    dev_name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU, {torch.get_num_threads()} threads"
    print(f"device: {dev_name}; torch {torch.__version__}; load average before: {load_avg()}")
    peak = matmul_flops(device)
    print(f"measured fp32 matmul (2048^3): {peak[0] / 1e9:.1f} GFLOP/s wall, {peak[1] / 1e9:.1f} GFLOP per CPU-second")
    rows: list[dict] = []
    for name in args.configs:
        rows += bench_config(name, device, peak, args.full, args.rk4_steps, args.euler_steps, args.budget)

    print("\n| config | params | one eval (2 branches) wall / CPU | GFLOP/eval | GFLOP/s (wall) | util. wall / CPU "
          "| 3 branches: 1 fwd | 3 fwds | ratio wall / CPU |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name in args.configs:
        e2 = next(r for r in rows if r["config"] == name and r["kind"] == "eval" and r["branches"] == 2)
        e3 = next(r for r in rows if r["config"] == name and r["kind"] == "eval" and r["branches"] == 3)
        print(f"| {name} ({e2['layers']}x{e2['D_h']}, J={e2['J']}) | {e2['params_M']}M | "
              f"{e2['seconds'] * 1e3:.1f} / {e2['cpu_seconds'] * 1e3:.1f} ms | "
              f"{e2['gflop']:.2f} | {e2['gflops_per_s']:.1f} | {e2['utilisation'] * 100:.0f}% / "
              f"{e2['utilisation_cpu'] * 100:.0f}% | "
              f"{e3['seconds'] * 1e3:.1f} ms | {e3['separate_seconds'] * 1e3:.1f} ms | "
              f"{e3['separate_over_batched']:.2f}x / {e3['separate_over_batched_cpu']:.2f}x |")
    print(f"\n4-s clip ({FRAMES} frames), w_text 2, w_skel 1 (2 branches): wall / process-CPU seconds "
          "(est = evaluations x eval time):")
    cols = [("rk4", s) for s in args.rk4_steps] + [("euler", s) for s in args.euler_steps]
    print("| config | " + " | ".join(f"{s} {n}" for s, n in cols) + " |")
    print("|---|" + "---|" * len(cols))
    for name in args.configs:
        cells = []
        for solver, steps in cols:
            r = next(r for r in rows if r["config"] == name and r["kind"] == "clip" and r["solver"] == solver
                     and r["steps"] == steps)
            cells.append(f"{r['seconds']:.1f} / {r['cpu_seconds']:.1f}" + (" est" if r["how"] == "est" else ""))
        print(f"| {name} | " + " | ".join(cells) + " |")

    try:
        from flowcore.model.textenc import MiniLMEncoder

        enc = MiniLMEncoder()
        t = timed(lambda: enc.encode(["a person walks forward happily and waves with the right hand"]), torch.device("cpu"), 5)
        print(f"\nMiniLM text encoding, one prompt: {t * 1e3:.1f} ms")
        rows.append(dict(kind="text_encoder", seconds=t))
    except Exception as exc:  # the encoder is optional for this benchmark
        print(f"\n(text encoder not timed: {exc})")
    print(f"load average after: {load_avg()}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.json.with_suffix(args.json.suffix + ".tmp")
        tmp.write_text(json.dumps(dict(device=dev_name, matmul_flops_wall=peak[0], matmul_flops_per_cpu_s=peak[1],
                                       load_average=load_avg(), rows=rows), indent=1))
        os.replace(tmp, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
