"""`flowreel study analyze --db`: the hosted study's answers database, analysed like downloaded files.

The database's participants become `study.Response`s and go through the same `study.analyze`
(attention checks, Wilson intervals, binomial tests), so a file-based and a hosted study give the
same numbers for the same answers. On top of that the database knows what files do not:

- exclusions: a participant who never finished the set (status active) is listed and excluded
  with that reason; screened-out participants are excluded by their failed checks;
- the platform status counts and per-participant attention pass rate;
- completion times (first arrival to finish, seconds) with median and 10th/90th percentiles, and a
  histogram (completion_times.png);
- CSV for R / pandas: judgments.csv (one row per answer, with the method chosen), participants.csv,
  preferences.csv (one row per comparison and criterion).
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from flowcore.base.atomic import atomic_write_bytes, atomic_write_text
from flowcore.batch import study as S
from flowcore.batch.study_server_db import SCHEMA_VERSION, Participant, open_readonly


def db_responses(db_path: str | Path, key: Mapping[str, Any]) -> tuple[list[S.Response], list[Participant], dict]:
    """(responses of finished participants, all participants, answer rows by participant id)."""
    db = open_readonly(db_path, key["token"])
    try:
        people = db.participants()
        rows: dict[int, list[tuple]] = {}
        for r in db.all_answers():
            rows.setdefault(r[0], []).append(r)
    finally:
        db.close()
    out = []
    for p in people:
        if p.status == "active":
            continue
        answers: dict[str, dict[str, str]] = {}
        for _, trial, crit, choice, *_ in rows.get(p.id, []):
            answers.setdefault(trial, {})[crit] = choice
        out.append(S.Response(p.label, p.set_no, key["token"], answers, f"{Path(db_path).name}#{p.id}"))
    return out, people, rows


def _pct(values: Sequence[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if len(values) else None


def analyze_db(db_path: str | Path, key: Mapping[str, Any], extra: Sequence[S.Response] = ()) -> dict:
    """The study summary of `study.analyze` plus the `hosted` section (see the module doc)."""
    responses, people, rows = db_responses(db_path, key)
    summary = S.analyze([*responses, *extra], key)
    by_file = {f"{Path(db_path).name}#{p.id}": p for p in people}
    trials, _ = S.key_trials(key)
    plist = summary["participants"]["list"]
    for entry in plist:
        p = by_file.get(entry["file"])
        if p is not None:
            entry.update(status=p.status, duration_s=(p.finished - p.created) if p.finished else None,
                         platform_reasons=p.reasons)
    for p in people:
        if p.status == "active":
            n = len({r[1] for r in rows.get(p.id, []) if trials.get(r[1], {}).get("kind") == "item"})
            plist.append({"participant": p.label, "set": p.set_no, "file": f"{Path(db_path).name}#{p.id}",
                          "answered_items": n, "included": False,
                          "reasons": ["did not finish the set"], "attention": None, "status": "active",
                          "duration_s": None, "platform_reasons": []})
    parts = summary["participants"]
    parts["total"] = len(plist)
    parts["excluded"] = parts["total"] - parts["included"]
    durations = [e["duration_s"] for e in plist if e.get("duration_s") is not None]
    checked = [e for e in plist if e.get("attention")]
    status_counts: dict[str, int] = {}
    for p in people:
        status_counts[p.status] = status_counts.get(p.status, 0) + 1
    summary["hosted"] = {
        "database": str(db_path), "schema": SCHEMA_VERSION, "platform": (key.get("platform") or {}).get("name"),
        "status": status_counts, "answers": sum(len(v) for v in rows.values()),
        "revisions": sum(r[7] for v in rows.values() for r in v),
        "attention_pass_rate": (sum(e["attention"]["passed"] == e["attention"]["checks"] for e in checked)
                                / len(checked)) if checked else None,
        "completion_s": {"n": len(durations), "median": _pct(durations, 50), "p10": _pct(durations, 10),
                         "p90": _pct(durations, 90)},
    }
    return summary


def plot_completion_times(summary: Mapping[str, Any], path: str | Path) -> Path:
    """Histogram of completion times (minutes) of finished participants."""
    from matplotlib.figure import Figure

    mins = [e["duration_s"] / 60 for e in summary["participants"]["list"] if e.get("duration_s") is not None]
    fig = Figure(figsize=(6.4, 2.8), dpi=130, layout="constrained")
    ax = fig.add_subplot()
    if mins:
        ax.hist(mins, bins=min(30, max(5, len(mins) // 3)), color="#2458c6")
        ax.axvline(float(np.median(mins)), color="#111", ls="--", lw=0.8, label=f"median {np.median(mins):.1f} min")
        ax.legend(fontsize=8, frameon=False)
    ax.set_xlabel("completion time (minutes)")
    ax.set_ylabel("participants")
    ax.set_title(f"Completion times ({len(mins)} finished)", fontsize=9)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    atomic_write_bytes(path, buf.getvalue())
    return Path(path)


def _cell(v: Any) -> Any:
    """A CSV cell that a spreadsheet will not run as a formula."""
    if isinstance(v, str) and v[:1] in ("=", "+", "-", "@", "\t", "\r"):
        return "'" + v
    return "" if v is None else v


def _csv(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for r in rows:
        w.writerow([_cell(v) for v in r])
    return buf.getvalue()


def write_csvs(summary: Mapping[str, Any], key: Mapping[str, Any], db_path: str | Path, out_dir: str | Path) -> dict:
    """judgments.csv, participants.csv and preferences.csv (see the module doc)."""
    out = Path(out_dir)
    trials, _ = S.key_trials(key)
    db = open_readonly(db_path, key["token"])
    try:
        people = {p.id: p for p in db.participants()}
        answers = db.all_answers()
    finally:
        db.close()
    included = {e["participant"] for e in summary["participants"]["list"] if e["included"]}
    j_rows = []
    for pid, trial, crit, choice, ms, first, updated, revs in answers:
        p, t = people[pid], trials.get(trial, {})
        side = t.get("left" if choice == "A" else "right") or {}
        j_rows.append([p.label, p.set_no, p.status, p.label in included, trial, t.get("kind"), t.get("item"),
                       crit, choice, side.get("method"), ms, first, updated, revs])
    p_rows = [[e["participant"], e["set"], e.get("status"), e["included"], "; ".join(e["reasons"]),
               (e.get("attention") or {}).get("checks"), (e.get("attention") or {}).get("passed"),
               e.get("duration_s")] for e in summary["participants"]["list"]]
    pref_rows = []
    for cmp in summary["comparisons"]:
        m1, m2 = cmp["methods"]
        for c in summary["criteria"]:
            d = cmp["criteria"][c["id"]]
            ci = d["ci95"][m1] or [None, None]
            pref_rows.append([m1, m2, c["id"], d["n"], d["wins"][m1], d["share"][m1], ci[0], ci[1], d["p_value"]])
    paths = {"judgments_csv": out / "judgments.csv", "participants_csv": out / "participants.csv",
             "preferences_csv": out / "preferences.csv"}
    atomic_write_text(paths["judgments_csv"], _csv(
        ["participant", "set", "status", "included", "trial", "kind", "item", "criterion", "choice",
         "chosen_method", "time_ms", "first_at", "updated_at", "revisions"], j_rows))
    atomic_write_text(paths["participants_csv"], _csv(
        ["participant", "set", "status", "included", "reasons", "checks", "checks_passed", "duration_s"], p_rows))
    atomic_write_text(paths["preferences_csv"], _csv(
        ["method_1", "method_2", "criterion", "n", "wins_1", "share_1", "ci95_low_1", "ci95_high_1", "p_value"],
        pref_rows))
    return paths


def write_db_results(summary: Mapping[str, Any], key: Mapping[str, Any], db_path: str | Path,
                     out_dir: str | Path) -> dict[str, Path]:
    """summary.json, results.html, preference.png, completion_times.png and the CSVs."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    plot_completion_times(summary, out / "completion_times.png")
    paths = S.write_results(summary, out)  # the page shows the hosted section when summary has it
    paths["completion_chart"] = out / "completion_times.png"
    paths.update(write_csvs(summary, key, db_path, out))
    atomic_write_text(paths["summary"], json.dumps(summary, indent=1))
    return paths
