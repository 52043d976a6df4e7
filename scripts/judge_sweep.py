"""Issue 12: the sampler settings of generation judged by the independent judge (flowreel eval judge).

    python scripts/judge_sweep.py [--data cache/data_v2] [--seeds 2] [--only NAME,...] [--table-only] [--out docs/results/judge_sweep.md]

Each setting runs `flowreel eval judge` (70 content x style labels x --seeds clips, heading from
x_gen, post-processing on) into runs/judge_sweep/<name> (a rerun with the same settings reuses its
generated clips) and the table lists, per setting: model evaluations per clip, content and style
accuracy (kNN / logistic), turn prompts turning the asked way, the median turn, the straight walks'
median |turn|, the share of contact frames faster than 20 cm/s, the lowest foot joint, and the
judge's wall time.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

#: name -> (solver, steps, w_text, checkpoint); model evaluations per clip: euler 1, heun 2, rk4 4 per
#: step. runs/base_9004: the step-9,004 model shipped before (`bash scripts/ablation_v2.sh base`);
#: runs/ft_v2*: the fine-tunes of scripts/ablation_v2.sh (ft_v2 is the shipped model since).
SETTINGS = {
    "base euler20": ("euler", 20, 2.0, "runs/base_9004"),
    "base euler40": ("euler", 40, 2.0, "runs/base_9004"),
    "base rk4x10": ("rk4", 10, 2.0, "runs/base_9004"),
    "base euler20 w_text 3": ("euler", 20, 3.0, "runs/base_9004"),
    "base euler20 w_text 4": ("euler", 20, 4.0, "runs/base_9004"),
    "ft_v2 euler20": ("euler", 20, 2.0, "runs/ft_v2"),
    "ft_v2_aug euler20": ("euler", 20, 2.0, "runs/ft_v2_aug"),
    "ft_v2 rk4x10": ("rk4", 10, 2.0, "runs/ft_v2"),
    "ft_v2_aug rk4x10": ("rk4", 10, 2.0, "runs/ft_v2_aug"),
}
EVALS_PER_STEP = {"euler": 1, "heun": 2, "rk4": 4}


def slug(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name).strip("_")


def run(name: str, data: str, seeds: int, flowreel: str, table_only: bool = False) -> dict:
    solver, steps, w_text, checkpoint = SETTINGS[name]
    out = Path("runs/judge_sweep") / slug(name)
    if table_only:
        return json.loads((out / "judge.json").read_text(encoding="utf-8"))
    cmd = [flowreel, "eval", "judge", "--data", data, "--out", str(out), "--threads", "1", "--quiet",
           "--solver", solver, "--steps", str(steps), "--w-text", str(w_text), "--seeds", str(seeds),
           "--no-loo"] + (["--checkpoint", checkpoint] if checkpoint else [])
    print(" ".join(cmd), file=sys.stderr, flush=True)
    subprocess.run(cmd, check=True)
    return json.loads((out / "judge.json").read_text(encoding="utf-8"))


def row(name: str, r: dict) -> str:
    solver, steps = SETTINGS[name][:2]
    o = r["rows"]["ours"]
    t, p = o["turn"], o["plausibility"]
    right = (t["walk-turn-left"]["share_right_way"] * t["walk-turn-left"]["n"]
             + t["walk-turn-right"]["share_right_way"] * t["walk-turn-right"]["n"])
    n_turn = t["walk-turn-left"]["n"] + t["walk-turn-right"]["n"]
    return (f"| {name} | {EVALS_PER_STEP[solver] * steps} | {o['n']} | {o['content']['knn']:.2f} / "
            f"{o['content']['logistic']:.2f} | {o['style']['knn']:.2f} / {o['style']['logistic']:.2f} | "
            f"{right / n_turn:.2f} | {t['walk-turn-left']['median']:+.0f} / {t['walk-turn-right']['median']:+.0f} | "
            f"{t['walk']['median_abs']:.0f} | {p['skate']['share_over']:.3f} | {p['lowest_foot_median']:.1f} | "
            f"{r['judge_wall_s']:.0f} |")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default="cache/data_v2")
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--only", default=None, help="comma list of setting names (default: all)")
    ap.add_argument("--flowreel", default=str(Path(sys.executable).with_name("flowreel")))
    ap.add_argument("--out", default=None, help="also write the table to this markdown file")
    ap.add_argument("--table-only", action="store_true", help="read the settings' earlier judge.json, run nothing")
    args = ap.parse_args()
    names = args.only.split(",") if args.only else list(SETTINGS)
    lines = ["| setting | model evals per clip | clips | content kNN / logistic | style kNN / logistic | "
             "turns the asked way | median turn left / right (deg) | walk median abs turn | "
             "contact frames > 20 cm/s | lowest foot joint cm | judge wall s |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name in names:
        lines.append(row(name, run(name, args.data, args.seeds, args.flowreel, args.table_only)))
        print(lines[-1], flush=True)
    text = "\n".join(lines) + "\n"
    print(text, end="")
    if args.out:
        Path(args.out).write_text(text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
