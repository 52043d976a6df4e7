"""Transport settings of retargeting on validation pairs (issue 11: "chosen on validation").

    python scripts/transport_sweep.py [--checkpoint CK] [--pairs 20] [--out runs/transport_sweep]

For every (tau_min, w_skel, steps) of the grid below, `flowreel eval retarget --split val` scores
ours (via FK, no post-processing: the transport itself) on the same validation pairs, user protocol;
prints a Markdown table of mean / median MSE x 10^3 and the win rate against Copy on those pairs.
Each setting is one CLI run (~15-25 s on 1 thread).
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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--pairs", type=int, default=20)
    ap.add_argument("--out", default="runs/transport_sweep")
    args = ap.parse_args()
    rows = []
    for tau, w, steps in itertools.product(TAUS, W_SKEL, STEPS):
        out = Path(args.out) / f"tau{tau}_w{w}_s{steps}"
        if not (out / "retarget.json").is_file():
            cmd = [sys.executable, "-m", "flowcore", "eval", "retarget", "--split", "val", "--pairs", str(args.pairs),
                   "--baseline-pairs", "1", "--val-pairs", "0", "--taus", str(tau), "--w-skel", str(w),
                   "--steps", str(steps), "--no-post", "--threads", "1", "--quiet", "--out", str(out)]
            if args.checkpoint:
                cmd += ["--checkpoint", args.checkpoint]
            subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        res = json.loads((out / "retarget.json").read_text(encoding="utf-8"))
        sel = [r for r in res["rows"] if r.get("ours_subset") and "fk" in r]
        fk = [r["fk"]["mse"] for r in sel]
        copy = [r["copy"]["mse"] for r in sel]
        win = sum(a < b for a, b in zip(fk, copy)) / len(sel)
        rows.append((tau, w, steps, statistics.fmean(fk), statistics.median(fk), win, statistics.fmean(copy),
                     statistics.median(copy)))
    print(f"| tau_min | w_skel | steps | ours mean | ours median | win vs Copy | (Copy mean / median: "
          f"{rows[0][6]:.3f} / {rows[0][7]:.3f}) |")
    print("|---|---|---|---|---|---|---|")
    for tau, w, steps, mean, med, win, _, _ in rows:
        print(f"| {tau} | {w} | {steps} | {mean:.3f} | {med:.3f} | {win:.2f} | |")
    best = min(rows, key=lambda r: r[3])
    print(f"\nlowest mean: tau_min {best[0]}, w_skel {best[1]}, steps {best[2]} ({best[3]:.3f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
