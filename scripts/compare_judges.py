"""Issue 25's ship decision: the judge runs of two models (`bash scripts/eval_model.sh NAME [CK]`) side by
side, as markdown (stdout) and JSON (--json FILE).

    python scripts/compare_judges.py runs/eval_model/shipped runs/eval_model/v3 --json docs/results/v3_judges.json

Reads NAME/{bandai2,new,turns}/judge.json. Accuracies are the judge's logistic classifier (kNN beside it),
fitted on real train-split takes only; "real" is the held-out test takes of the same labels.
Done criteria checked: each new content judged as itself at >= 0.8 of real capture's accuracy (over the
five styles); held-out turn phrasings turning 45-135 degrees the asked way in >= 80% of clips.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

TURN_SIGN = {"walk-turn-left": +1, "walk-turn-right": -1}


def _load(d: Path, part: str) -> dict | None:
    p = d / part / "judge.json"
    return json.loads(p.read_text()) if p.is_file() else None


def _acc(clips: list[dict], key: str, clf: str, sel=lambda c: True) -> tuple[float | None, int]:
    cs = [c for c in clips if sel(c)]
    if not cs:
        return None, 0
    return sum(c[f"pred_{key}"][clf] == c[key] for c in cs) / len(cs), len(cs)


def _f(x: float | None, d: int = 2) -> str:
    return "-" if x is None else f"{x:.{d}f}"


def regression(a: dict, b: dict, names: tuple[str, str]) -> tuple[list[str], dict]:
    rows = {"real": a["rows"]["real"], names[0]: a["rows"]["ours"], names[1]: b["rows"]["ours"]}
    L = ["| row | n | content logistic / kNN | style logistic / kNN | turn left: right way | turn right: right way "
         "| lowest foot (cm) | frames below y=0 | skate mean (cm/s) | joint accel (cm/s²) |", "|---|" + "---|" * 9]
    out = {}
    cts, sts = set(a["settings"]["contents"] or ()), set(a["settings"]["styles"] or ())
    same = lambda c: (not cts or c["content"] in cts) and (not sts or c["style"] in sts)  # noqa: E731
    for k, r in rows.items():
        t, p = r["turn"], r["plausibility"]
        n, acc = r["n"], {"content": r["content"], "style": r["style"]}
        if k == "real":  # the test takes of these labels only (the plausibility columns pool all test takes)
            acc = {key: {clf: _acc(r["clips"], key, clf, same)[0] for clf in ("logistic", "knn")}
                   for key in ("content", "style")}
            n = _acc(r["clips"], "content", "logistic", same)[1]
        e = {"n": n, "content": acc["content"], "style": acc["style"],
             "turn_left": t.get("walk-turn-left", {}).get("share_right_way"),
             "turn_right": t.get("walk-turn-right", {}).get("share_right_way"),
             "lowest_foot": p["lowest_foot_median"], "below_floor": p["below_floor_share"],
             "skate_mean": p["skate"]["mean"], "accel": p["acceleration_mean"]}
        out[k] = e
        L.append(f"| {k} | {e['n']} | {_f(e['content']['logistic'])} / {_f(e['content']['knn'])} | "
                 f"{_f(e['style']['logistic'])} / {_f(e['style']['knn'])} | {_f(e['turn_left'])} | "
                 f"{_f(e['turn_right'])} | {_f(e['lowest_foot'], 1)} | {_f(e['below_floor'], 3)} | "
                 f"{_f(e['skate_mean'], 1)} | {_f(e['accel'], 0)} |")
    return L, out


def new_contents(a: dict, b: dict, names: tuple[str, str]) -> tuple[list[str], dict]:
    real, ga, gb = a["rows"]["real"]["clips"], a["rows"]["ours"]["clips"], b["rows"]["ours"]["clips"]
    contents = a["settings"]["contents"] or sorted({c["content"] for c in ga})
    styles = a["settings"]["styles"] or sorted({c["style"] for c in ga})
    L = [f"| content | real: n, content acc | {names[0]} | {names[1]} | {names[1]} / real | >= 0.8 x real |",
         "|---|---|---|---|---|---|"]
    out: dict = {"per_content": {}, "per_style": {}}
    passed = 0
    for ct in contents:
        r, nr = _acc(real, "content", "logistic", lambda c, ct=ct: c["content"] == ct)
        x, _ = _acc(ga, "content", "logistic", lambda c, ct=ct: c["content"] == ct)
        y, ny = _acc(gb, "content", "logistic", lambda c, ct=ct: c["content"] == ct)
        ratio = None if not r or y is None else y / r
        ok = ratio is not None and ratio >= 0.8
        passed += ok
        out["per_content"][ct] = {"real": r, "real_n": nr, names[0]: x, names[1]: y, "n": ny, "ratio": ratio, "pass": ok}
        L.append(f"| {ct} | {nr}, {_f(r)} | {_f(x)} | {_f(y)} | {_f(ratio)} | {'yes' if ok else 'no'} |")
    out["passed"], out["contents"] = passed, len(contents)
    L += ["", f"{passed} of {len(contents)} contents at >= 0.8 of real capture's accuracy (contents without real "
          "held-out takes cannot pass).", "",
          f"| style | {names[0]} content acc | {names[1]} content acc | {names[0]} style acc | {names[1]} style acc |",
          "|---|---|---|---|---|"]
    for st in styles:
        sel = lambda c, st=st: c["style"] == st  # noqa: E731
        cells = [_acc(g, k, "logistic", sel)[0] for k in ("content", "style") for g in (ga, gb)]
        out["per_style"][st] = dict(zip([f"{names[0]}_content", f"{names[1]}_content", f"{names[0]}_style",
                                         f"{names[1]}_style"], cells))
        L.append(f"| {st} | " + " | ".join(_f(c) for c in cells) + " |")
    return L, out


def turns(a: dict, b: dict, names: tuple[str, str]) -> tuple[list[str], dict]:
    real = a["rows"]["real"]["turn"]
    L = ["| model | turn-left median | turn-right median | 45-135 deg the asked way | within 45 deg of the real "
         "median | n |", "|---|---|---|---|---|---|"]
    out = {}
    for nm, res in zip(names, (a, b)):
        clips = [c for c in res["rows"]["ours"]["clips"] if c["content"] in TURN_SIGN]
        good = [45 <= TURN_SIGN[c["content"]] * c["turn_deg"] <= 135 for c in clips]
        near = [abs(c["turn_deg"] - real[c["content"]]["median"]) <= 45 for c in clips if c["content"] in real]
        med = {ct: sorted(c["turn_deg"] for c in clips if c["content"] == ct) for ct in TURN_SIGN}
        m = {ct: (v[len(v) // 2] if v else None) for ct, v in med.items()}
        e = {"share_45_135": sum(good) / len(good) if good else None,
             "share_within_45_of_real": sum(near) / len(near) if near else None, "median": m, "n": len(clips),
             "prompts": sorted({c["prompt"] for c in clips})}
        out[nm] = e
        L.append(f"| {nm} | {_f(m['walk-turn-left'], 0)} | {_f(m['walk-turn-right'], 0)} | "
                 f"{_f(e['share_45_135'])} | {_f(e['share_within_45_of_real'])} | {len(clips)} |")
    L.append(f"| real takes | {_f(real.get('walk-turn-left', {}).get('median'), 0)} | "
             f"{_f(real.get('walk-turn-right', {}).get('median'), 0)} | | | |")
    return L, out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("a", type=Path, help="the baseline's eval_model folder (the shipped model)")
    ap.add_argument("b", type=Path, help="the candidate's eval_model folder")
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = ap.parse_args(argv)
    names = (args.a.name, args.b.name)
    out: dict = {"a": str(args.a), "b": str(args.b)}
    L: list[str] = []
    for part, title, fn in (("bandai2", "Bandai-2 labels (no regression)", regression),
                            ("new", "Bandai-1 contents x five styles", new_contents),
                            ("turns", "Turns in phrasings held out of training", turns)):
        a, b = _load(args.a, part), _load(args.b, part)
        if a is None or b is None:
            L += [f"## {title}", "", f"(missing: {part}/judge.json)", ""]
            continue
        lines, out[part] = fn(a, b, names)
        L += [f"## {title}", "", *lines, ""]
    print("\n".join(L))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
