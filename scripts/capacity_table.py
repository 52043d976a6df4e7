"""Table of the capacity sweep (scripts/capacity_sweep.sh): per model size, the training reached at
equal CPU time and what it retargets.

    python scripts/capacity_table.py runs/capacity [--out docs/results/capacity.md]

Per size d (runs/capacity/d<d>/log.jsonl and eval_d<d>/retarget.json): parameters, steps done and
steps per CPU second in the budget, the EMA validation loss at 5 and 10 CPU-minutes (the last
record before each) and at the end of the budget, and the user-protocol retargeting MSE (x 10^3, mean / median, win rate
against Copy) of ours via FK on the evaluation's pairs, with Copy and Copy + floor on the same pairs.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
from pathlib import Path


def _records(log: Path) -> list[dict]:
    return [json.loads(line) for line in log.read_text(encoding="utf-8").splitlines() if line.strip()]


def _val_at(recs: list[dict], cpu_s: float) -> str:
    vals = [r for r in recs if "val_loss" in r and r["cpu_s"] <= cpu_s + 1.0]
    return f"{vals[-1]['val_loss']:.3f}" if vals else "-"


def _retarget(path: Path) -> str:
    if not path.is_file():
        return "- | - | -"
    rows = [r for r in json.loads(path.read_text(encoding="utf-8"))["rows"] if "fk" in r]
    cell = []
    for key in ("fk", "copy_floor", "copy"):
        v = [r[key]["mse"] for r in rows if key in r]
        cell.append(f"{statistics.fmean(v):.3f} / {statistics.median(v):.3f}" if v else "-")
    win = sum(r["fk"]["mse"] < r["copy"]["mse"] for r in rows) / max(len(rows), 1)
    return f"{cell[0]} ({win:.2f}) | {cell[1]} | {cell[2]}"


def table(root: Path) -> str:
    lines = ["| d per joint | parameters | steps in budget | steps per CPU s | val loss @5 / 10 CPU-min | val loss at the budget | "
             "ours via FK mean / median (win vs Copy) | Copy + floor | Copy |",
             "|---|---|---|---|---|---|---|---|---|"]
    for run in sorted(root.glob("d*/log.jsonl"), key=lambda p: int(p.parent.name[1:])):
        d = int(run.parent.name[1:])
        recs = _records(run)
        last = recs[-1]
        params = _parameters(run.parent / "checkpoint")
        final = next((r["val_loss"] for r in reversed(recs) if "val_loss" in r), float("nan"))
        lines.append(f"| {d} | {params} | {last['step']} | {last['step'] / last['cpu_s']:.2f} | "
                     f"{_val_at(recs, 300)} / {_val_at(recs, 600)} | {final:.3f} | "
                     f"{_retarget(root / f'eval_d{d}' / 'retarget.json')} |")
    return "\n".join(lines) + "\n"


def _parameters(ckpt: Path) -> str:
    """Parameter count (millions) of the checkpoint's model.safetensors, from its header's tensor
    shapes (the format: an 8-byte little-endian length, then that many bytes of JSON)."""
    path = ckpt / "model.safetensors"
    if not path.is_file():
        return "-"
    with path.open("rb") as fh:
        header = json.loads(fh.read(int.from_bytes(fh.read(8), "little")))
    n = sum(math.prod(v["shape"]) for k, v in header.items() if k != "__metadata__")
    return f"{n / 1e6:.2f}M"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("root", type=Path)
    ap.add_argument("--out", default=None, help="also write the table to this markdown file")
    args = ap.parse_args()
    text = table(args.root)
    print(text, end="")
    if args.out:
        Path(args.out).write_text(text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
