"""Validation-loss curves of training runs as one markdown table (the model card's and RESULTS.md's).

    python scripts/val_curve.py runs/default runs/ablation_no_joint_attention [--every 1000] [--until 3376]

Reads each run's `log.jsonl` (written by `flowreel train`; the EMA validation loss on fixed noise every
`eval_every` steps) and prints one row per run and loss block, one column per evaluated step that all
runs share, so runs compare at equal training.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def val_points(run: Path) -> dict[int, dict[str, float]]:
    """{step: {"val_loss", "val_loss_gen", "val_loss_ret"}} from RUN/log.jsonl; the last record of a
    step wins (a resumed run may log a step twice)."""
    log = run / "log.jsonl"
    if not log.is_file():
        raise SystemExit(f"val_curve: {log} not found (expected a `flowreel train` run directory)")
    out: dict[int, dict[str, float]] = {}
    for n, line in enumerate(log.read_text().splitlines(), 1):
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as exc:
            raise SystemExit(f"val_curve: {log}:{n}: not JSON ({exc})") from exc
        if "val_loss" in rec:
            out[int(rec["step"])] = {k: float(rec[k]) for k in ("val_loss", "val_loss_gen", "val_loss_ret") if k in rec}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path, help="run directories (flowreel train --out)")
    ap.add_argument("--every", type=int, default=500, help="keep steps that are multiples of this (default 500)")
    ap.add_argument("--until", type=int, default=None, help="drop steps above this")
    args = ap.parse_args(argv)
    curves = {r: val_points(r) for r in args.runs}
    steps = sorted(set.intersection(*(set(c) for c in curves.values())))
    steps = [s for s in steps if s % args.every == 0 and (args.until is None or s <= args.until)]
    if not steps:
        print("val_curve: the runs share no evaluated step", file=sys.stderr)
        return 1
    print("| run | block | " + " | ".join(str(s) for s in steps) + " |")
    print("|---|---|" + "---|" * len(steps))
    for run, c in curves.items():
        for key, name in (("val_loss", "gen + ret"), ("val_loss_gen", "gen"), ("val_loss_ret", "ret")):
            print(f"| {run.name} | {name} | " + " | ".join(f"{c[s][key]:.3f}" for s in steps) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
