"""Per-group retargeting table from `flowreel eval retarget` outputs (retarget.json).

    python scripts/retarget_groups.py NAME=runs/eval_a/retarget.json [NAME=...] [--out docs/results/x.md]

Issue 11 asks for the result on the held-out character (pairs whose target is Goblin_m, the
character no training clip is on: strata "unseen character" and "unseen motion + character") and on held-out motions
(strata "unseen motion" and "unseen motion + character"), each against Copy on the same pairs. Rows: every method of
each file on the pairs where ours ran (`ours_subset`). MSE x 10^3 of the user protocol.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

from flowcore.evaluation.retargeting import BASELINES, STRATA

UNSEEN_MOTION, UNSEEN_CHARACTER, BOTH, _SEEN = STRATA  # the evaluation's stratum names, never retyped

GROUPS = {
    "all": lambda r: True,
    "held-out character": lambda r: r["stratum"] in (UNSEEN_CHARACTER, BOTH),
    "held-out motion": lambda r: r["stratum"] in (UNSEEN_MOTION, BOTH),
}
METHODS = (("copy", "Copy"), ("copy_ik", "Copy + IK"), ("copy_floor", "Copy + floor"), ("fk", "ours via FK"),
           ("post", "ours + post"))


def table(named: list[tuple[str, dict]]) -> str:
    lines = ["| model | group | pairs | method | MSE mean | median | win vs Copy | foot skate cm/s |",
             "|---|---|---|---|---|---|---|---|"]
    for name, res in named:
        rows = [r for r in res["rows"] if r.get("ours_subset") and "fk" in r]
        for g, keep in GROUPS.items():
            sel = [r for r in rows if keep(r)]
            if not sel:
                continue
            for key, label in METHODS:
                if name != named[0][0] and key in BASELINES:
                    continue  # the baselines are the same pairs in every file: list them once
                vals = [r[key]["mse"] for r in sel if key in r]
                if not vals:
                    continue
                win = "-" if key == "copy" else \
                    f"{sum(r[key]['mse'] < r['copy']['mse'] for r in sel if key in r) / len(vals):.2f}"
                sk = [r[key]["skate"] for r in sel if key in r and r[key].get("skate") is not None]
                lines.append(f"| {name} | {g} | {len(vals)} | {label} | {statistics.fmean(vals):.3f} | "
                             f"{statistics.median(vals):.3f} | {win} | "
                             f"{statistics.fmean(sk) if sk else float('nan'):.2f} |")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results", nargs="+", metavar="NAME=retarget.json")
    ap.add_argument("--out", default=None, help="also write the table to this markdown file")
    args = ap.parse_args()
    named = []
    for item in args.results:
        name, _, path = item.partition("=")
        named.append((name, json.loads(Path(path).read_text(encoding="utf-8"))))
    pairs = [sorted((r["motion"], r["source"], r["target"]) for r in res["rows"] if r.get("ours_subset"))
             for _, res in named]
    if any(p != pairs[0] for p in pairs):
        raise SystemExit("the files were run on different pairs; compare them on the same --pairs and --seed")
    md = table(named)
    print(md)
    if args.out:
        Path(args.out).write_text(md, encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
