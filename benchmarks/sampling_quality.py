"""Quality against cost of the sampler settings: which solver x steps buys what, for generation,
FlowEdit text edits and retargeting, measured with the repository's evaluations.

    # parts can run in parallel (one thread each) and are merged by --report
    python benchmarks/sampling_quality.py generation --settings rk4:100 --limit 64 --json out/sq/gen_ref.json
    python benchmarks/sampling_quality.py generation --settings euler:5,euler:10,euler:20,heun:10,rk4:25 \
        --limit 64 --json out/sq/gen.json
    python benchmarks/sampling_quality.py retarget --steps 100,20,10,5 --pairs 24 --json out/sq/ret.json
    python benchmarks/sampling_quality.py edit --steps 100,20,10,5 --limit 16 --json out/sq/edit.json
    python benchmarks/sampling_quality.py timing --settings rk4:100,rk4:25,heun:10,euler:20,euler:10,euler:5 \
        --repeats 5 --json out/sq/timing.json          # the cost column alone, on a quiet machine
    python benchmarks/sampling_quality.py report out/sq/*.json --md docs/results/sampling_quality.md \
        --plot docs/results/sampling_quality.png

What each part measures
  generation  `flowcore.evaluation.generation.evaluate_generation` (the learned evaluator; R@1, FID, CLIP-score,
              mean +- 95% CI over 20 draws) on the first --limit test clips for every solver:steps,
              beside the real row. Cost: wall seconds of one 4-s clip as `flowreel generate` makes it
              (api.generate, post-processing on, 1 thread, median of --repeats), measured in the same run.
  retarget    `evaluate_retarget_user` (the protocol of docs/RESULTS.md: Mixamo BVH pairs as delivered,
              world frame, whole clips) at the default tau_min for every step count, on the same pairs;
              Copy's row comes with each. Cost: seconds of model time per second of source (printed by
              the evaluation).
  edit        `evaluate_edit` (edit accuracy / preservation proxies of docs/RESULTS.md) at the default
              tau_min for every number of steps over [tau_min, 1] (what `flowreel edit --steps N` runs).

The evaluator (`runs/evaluator`, `flowreel eval train-evaluator --data cache/data_v2`) and the data
cache (`flowreel data build`) must exist. Threads: 1 per process (flowcore.base.defaults.THREADS).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def clip_seconds(solver: str, steps: int, repeats: int) -> float:
    """Median wall seconds of one 4-s clip, `flowreel generate` style (post-processing on)."""
    from flowcore.model import api
    from flowcore.evaluation.common import load_engine

    eng = load_engine(None)
    api.generate(eng, "a person walks forward", steps=1, solver="euler")  # warm-up (prompt cache, allocator)
    ts = []
    for r in range(repeats):
        t0 = time.perf_counter()
        api.generate(eng, "a person walks forward", seconds=4.0, solver=solver, steps=steps, seed=r)
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def part_generation(args) -> dict:
    from flowcore.evaluation.generation import evaluate_generation
    from flowcore.evaluation.settings import GenerationSettings

    rows = []
    for spec in args.settings.split(","):
        solver, steps = spec.split(":")
        s = GenerationSettings(solver=solver, steps=int(steps), mm_prompts=args.mm_prompts)
        t0 = time.time()
        res = evaluate_generation(args.evaluator, args.data, settings=s, limit=args.limit, nn_baseline=False,
                                  progress=not args.quiet)
        real, ours = res["rows"][0], res["rows"][1]
        rows.append({"part": "generation", "solver": solver, "steps": int(steps),
                     "clip_s": round(clip_seconds(solver, int(steps), args.repeats), 3),
                     "eval_wall_s": round(time.time() - t0, 1), "clips": res["clips"],
                     "metrics": {k: ours[k] for k in ("R@1", "R@2", "R@3", "FID", "diversity", "multimodality", "clip_score") if k in ours},
                     "real": {k: real[k] for k in ("R@1", "R@2", "R@3", "FID", "diversity", "multimodality", "clip_score") if k in real},
                     "load": _load()})
        print(json.dumps(rows[-1])[:400], flush=True)
    return {"part": "generation", "rows": rows}


def part_timing(args) -> dict:
    """Only the cost column: seconds per 4-s clip for every solver:steps, all in one process (rerun
    it on a quiet machine; `report` takes these over the generation part's own timings)."""
    rows = [{"part": "timing", "solver": sp.split(":")[0], "steps": int(sp.split(":")[1]),
             "clip_s": round(clip_seconds(sp.split(":")[0], int(sp.split(":")[1]), args.repeats), 3), "load": _load()}
            for sp in args.settings.split(",")]
    for r in rows:
        print(json.dumps(r), flush=True)
    return {"part": "timing", "rows": rows}


def part_retarget(args) -> dict:
    from flowcore.base.defaults import RETARGET
    from flowcore.evaluation.retargeting import evaluate_retarget_user
    from flowcore.evaluation.settings import UserRetargetSettings

    rows = []
    for steps in [int(x) for x in args.steps.split(",")]:
        # val_pairs=0: no tau sweep, the default tau_min (what `flowreel retarget` uses)
        s = UserRetargetSettings(pairs=args.pairs, baseline_pairs=args.pairs, val_pairs=0, taus=(RETARGET.tau_min,),
                                 steps=steps, old_protocol=False)
        t0 = time.time()
        res = evaluate_retarget_user(args.data_root, settings=s, progress=not args.quiet)
        summ = {m: {"mse": d["metrics"]["mse"], "win_vs_copy": d["win_vs_copy"],
                    "foot_skate": d["metrics"].get("foot_skate")} for m, d in res["ours_subset"].items()}
        rows.append({"part": "retarget", "solver": "euler", "steps": steps, "tau_min": res["chosen_tau"],
                     "pairs": res["ours_pairs"], "summary": summ,
                     "s_per_source_s": res["cost"].get("post", res["cost"].get("fk", {})).get("s_per_motion_s"),
                     "eval_wall_s": round(time.time() - t0, 1), "load": _load()})
        print(json.dumps(rows[-1])[:600], flush=True)
    return {"part": "retarget", "rows": rows}


def part_edit(args) -> dict:
    from flowcore.base.defaults import EDIT
    from flowcore.evaluation.editing import evaluate_edit
    from flowcore.evaluation.settings import EditSettings

    rows = []
    for steps in [int(x) for x in args.steps.split(",")]:
        grid = round(steps / (1.0 - EDIT.tau_min))  # evaluate_edit's steps are over [0, 1]
        s = EditSettings(taus=(EDIT.tau_min,), steps=grid, limit=args.limit)
        t0 = time.time()
        res = evaluate_edit(args.evaluator, args.data, settings=s, progress=not args.quiet)
        flow = {fam: {m: a for m, a in d["methods"].items() if m.startswith("FlowEdit")}
                for fam, d in res["families"].items()}  # family -> "FlowEdit tau_min=.." -> metric -> summary
        rows.append({"part": "edit", "solver": "euler", "steps": steps, "grid_steps": grid, "tau_min": EDIT.tau_min,
                     "edits": res["edits"], "families": flow, "eval_wall_s": round(time.time() - t0, 1),
                     "load": _load()})
        print(json.dumps(rows[-1])[:600], flush=True)
    return {"part": "edit", "rows": rows}


# ----------------------------------------------------------------------------------------- report
def _est(e: dict | None, digits: int = 3) -> str:
    if not e or e.get("mean") is None:
        return "-"
    return f"{e['mean']:.{digits}f} ± {e.get('ci95', 0.0):.{digits}f}"


def report(args) -> None:
    parts: dict[str, list[dict]] = {}
    for f in args.files:
        d = json.loads(Path(f).read_text())
        parts.setdefault(d["part"], []).extend(d["rows"])
    lines = ["# Sampler settings: quality against cost", "",
             f"Generated by `python benchmarks/sampling_quality.py report {' '.join(args.files)}`.", ""]
    timing = {(r["solver"], r["steps"]): r["clip_s"] for r in parts.get("timing", [])}
    for r in parts.get("generation", []):
        r["clip_s"] = timing.get((r["solver"], r["steps"]), r["clip_s"])
    gen = sorted(parts.get("generation", []), key=lambda r: r["clip_s"])
    if gen:
        real = gen[0]["real"]
        lines += [f"## Generation ({gen[0]['clips']} test clips, learned evaluator, mean ± 95% CI)", "",
                  "| solver x steps | s per 4-s clip | R@1 ↑ | FID ↓ | CLIP-score ↑ |", "|---|---|---|---|---|",
                  f"| real motions | - | {_est(real.get('R@1'))} | {_est(real.get('FID'), 4)} | "
                  f"{_est(real.get('clip_score'))} |"]
        for r in gen:
            m = r["metrics"]
            lines.append(f"| {r['solver']} x {r['steps']} | {r['clip_s']:.2f} | {_est(m.get('R@1'))} "
                         f"| {_est(m.get('FID'), 4)} | {_est(m.get('clip_score'))} |")
        lines.append("")
    ret = sorted(parts.get("retarget", []), key=lambda r: r["steps"])
    if ret:
        lines += [f"## Retargeting ({ret[0]['pairs']} Mixamo test pairs as delivered, tau_min {ret[0]['tau_min']:g}; "
                  "MSE x 10³ of the protocol in docs/RESULTS.md)", "",
                  "| steps over [tau_min, 1] | ours + post mean | median | win vs Copy | Copy mean | median "
                  "| s per s of source |", "|---|---|---|---|---|---|---|"]
        nan = float("nan")
        for r in ret:
            op, cp = r["summary"].get("post", {}), r["summary"].get("copy", {})
            lines.append(f"| {r['steps']} | {op.get('mse', {}).get('mean', nan):.4f} | {op.get('mse', {}).get('median', nan):.4f} "
                         f"| {op.get('win_vs_copy', {}).get('win', nan):.2f} | {cp.get('mse', {}).get('mean', nan):.3f} "
                         f"| {cp.get('mse', {}).get('median', nan):.3f} | {r.get('s_per_source_s') or nan:.2f} |")
        lines.append("")
    ed = sorted(parts.get("edit", []), key=lambda r: r["steps"])
    if ed:
        lines += [f"## Text edits ({ed[0]['edits']} edits, FlowEdit at tau_min {ed[0]['tau_min']:g}; proxies of "
                  "docs/RESULTS.md: edit accuracy, preservation)", "",
                  "| steps over [tau_min, 1] | family | edit acc ↑ | kept source label | metrics (mean / median) |",
                  "|---|---|---|---|---|"]
        for r in ed:
            for fam, methods in r["families"].items():
                for a in methods.values():
                    rest = ", ".join(f"{k} {v.get('mean', float('nan')):.3f} / {v.get('median', float('nan')):.3f}"
                                     for k, v in a.items() if k not in ("edit_acc", "kept_source_label"))
                    lines.append(f"| {r['steps']} | {fam} | {a['edit_acc']['mean']:.3f} | "
                                 f"{a['kept_source_label']['mean']:.3f} | {rest} |")
        lines.append("")
    text = "\n".join(lines)
    if args.md:
        Path(args.md).write_text(text + "\n")
    print(text)
    if args.plot and gen:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
        for ax, key, name in ((axes[0], "r1", "R@1 (higher is better)"), (axes[1], "fid", "FID (lower is better)")):
            for r in gen:
                m = r["metrics"]
                e = m["R@1"] if key == "r1" else m["FID"]
                ax.errorbar(r["clip_s"], e["mean"], yerr=e.get("ci95", 0), fmt="o", capsize=3)
                ax.annotate(f"{r['solver']}x{r['steps']}", (r["clip_s"], e["mean"]), textcoords="offset points",
                            xytext=(4, 4), fontsize=7)
            ax.set_xscale("log")
            ax.set_xlabel("seconds per 4-s clip (1 thread, post-processing on)")
            ax.set_title(name, fontsize=9)
        fig.tight_layout()
        fig.savefig(args.plot, dpi=120)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="part", required=True)
    for name in ("generation", "timing", "retarget", "edit"):
        p = sub.add_parser(name)
        p.add_argument("--evaluator", default=str(REPO / "runs" / "evaluator"))
        p.add_argument("--data", default=str(REPO / "cache" / "data_v2"))
        p.add_argument("--data-root", default=str(REPO.parent / "shared" / "data"))
        p.add_argument("--json", required=True)
        p.add_argument("--quiet", action="store_true")
        p.add_argument("--repeats", type=int, default=3, help="timing repeats per setting")
        if name in ("generation", "timing"):
            p.add_argument("--settings", default="rk4:100,rk4:25,heun:10,euler:40,euler:20,euler:10,euler:5")
            p.add_argument("--limit", type=int, default=64)
            p.add_argument("--mm-prompts", type=int, default=8, help="multimodality prompts (x 4 samples)")
        else:
            p.add_argument("--steps", default="100,40,20,10,5")
            p.add_argument("--pairs", type=int, default=24)
            p.add_argument("--limit", type=int, default=16)
    p = sub.add_parser("report")
    p.add_argument("files", nargs="+")
    p.add_argument("--md")
    p.add_argument("--plot")
    args = ap.parse_args()
    if args.part == "report":
        report(args)
        return
    import torch

    from flowcore.base.defaults import THREADS

    torch.set_num_threads(THREADS)
    out = {"generation": part_generation, "timing": part_timing, "retarget": part_retarget,
           "edit": part_edit}[args.part](args)
    out.update({"threads": THREADS, "cpus": os.cpu_count(), "argv": sys.argv})
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
