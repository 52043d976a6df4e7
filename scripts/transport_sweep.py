"""Transport settings of retargeting on validation pairs (issue 11: "chosen on validation").

    python scripts/transport_sweep.py [--grid skeleton|text] [--checkpoint CK] [--pairs 20] [--out runs/transport_sweep]

For every setting of the grid, `flowreel eval retarget --split val` scores ours (via FK, no
post-processing: the transport itself) on the same validation pairs, user protocol; prints a
Markdown table of mean / median MSE x 10^3 and the win rate against Copy on those pairs. Each
setting is one CLI run (~15-25 s on 1 thread).

--grid skeleton (the first sweep, before the floor step: `--no-floor`): tau_min x w_skel x steps.
--grid text (with the floor step, the default since): the paper's text term C0 / C1 / C2 (empty
text, the motion's own caption, a length-matched counterfactual caption; w_text 0.25 and 1.0 on both
branches) and n_avg 1 / 4, at tau_min 0.5 and 0.9, w_skel 0.8, 5 steps.
"""

from __future__ import annotations

import argparse
import itertools
import json
import statistics
import subprocess
import sys
from pathlib import Path

TAUS = (0.5, 0.7, 0.9)
W_SKEL = (0.5, 0.8, 1.5, 3.0)
STEPS = (5, 20)


def skeleton_grid() -> list[tuple[str, list[str]]]:
    """(directory name, extra eval flags) of the tau_min x w_skel x steps grid, floor step off."""
    return [(f"tau{tau}_w{w}_s{steps}", ["--taus", str(tau), "--w-skel", str(w), "--steps", str(steps), "--no-floor"])
            for tau, w, steps in itertools.product(TAUS, W_SKEL, STEPS)]


def text_grid() -> list[tuple[str, list[str]]]:
    """C0 / C1 / C2 x w_text and n_avg at two start steps, floor step on (the defaults otherwise)."""
    out = []
    for tau in (0.5, 0.9):
        base = ["--taus", str(tau), "--w-skel", "0.8", "--steps", "5"]
        out.append((f"text_tau{tau}_C0", base))
        for text, w in itertools.product(("caption", "counterfactual"), (0.25, 1.0)):
            out.append((f"text_tau{tau}_{text}_w{w}", base + ["--text", text, "--w-text", str(w)]))
        out.append((f"text_tau{tau}_C0_navg4", base + ["--n-avg", "4"]))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--grid", choices=("skeleton", "text"), default="skeleton")
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--pairs", type=int, default=20)
    ap.add_argument("--out", default="runs/transport_sweep")
    args = ap.parse_args()
    rows = []
    for name, flags in (skeleton_grid() if args.grid == "skeleton" else text_grid()):
        out = Path(args.out) / name
        if not (out / "retarget.json").is_file():
            cmd = [sys.executable, "-m", "flowcore", "eval", "retarget", "--split", "val", "--pairs", str(args.pairs),
                   "--baseline-pairs", "1", "--val-pairs", "0", "--no-post", "--threads", "1", "--quiet",
                   "--out", str(out), *flags]
            if args.checkpoint:
                cmd += ["--checkpoint", args.checkpoint]
            subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        res = json.loads((out / "retarget.json").read_text(encoding="utf-8"))
        sel = [r for r in res["rows"] if r.get("ours_subset") and "fk" in r]
        fk = [r["fk"]["mse"] for r in sel]
        copy = [r["copy"]["mse"] for r in sel]
        win = sum(a < b for a, b in zip(fk, copy)) / len(sel)
        rows.append((name, statistics.fmean(fk), statistics.median(fk), win, statistics.fmean(copy),
                     statistics.median(copy)))
    print(f"| setting | ours mean | ours median | win vs Copy | (Copy mean / median: {rows[0][4]:.3f} / "
          f"{rows[0][5]:.3f}) |")
    print("|---|---|---|---|---|")
    for name, mean, med, win, _, _ in rows:
        print(f"| {name} | {mean:.3f} | {med:.3f} | {win:.2f} | |")
    best = min(rows, key=lambda r: r[1])
    print(f"\nlowest mean: {best[0]} ({best[1]:.3f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
