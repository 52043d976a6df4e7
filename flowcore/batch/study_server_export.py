"""`flowreel study export --format csv`: the study's stimuli for a lab's own platform.

Writes into OUT: `clips/` (the participant folder's side-by-side clips, unchanged: left panel is A,
right is B), `trials.csv` (one row per trial, in the set's order: set, position, study token, trial
id, clip file, source clip, prompts, and which letter each side carries) and `criteria.csv` (the
questions). A Qualtrics / Gorilla / jsPsych / PsychoPy loop reads trials.csv as its conditions file
and shows `clip` with one A/B question per criterion. Responses saved by that platform as
study,set,participant,trial,criterion,choice rows are read back by `flowreel study analyze`.

Only the participant folder is read (the survey data embedded in each set page), never the key,
so the export is as blind as the participant folder and can be handed to a lab as it is.
"""

from __future__ import annotations

import csv
import io
import json
import re
import shutil
from pathlib import Path
from typing import Any

from flowcore.base.atomic import atomic_write_text
from flowcore.base.errors import InputError

DATA_RE = re.compile(r'<script type="application/json" id="survey-data">(.*?)</script>', re.S)
CLIP_RE = re.compile(r"^clips/[A-Za-z0-9_-]{1,64}\.mp4$")
TRIAL_FIELDS = ("set", "position", "study", "trial", "clip", "source_clip", "prompt", "source_prompt",
                "left", "right")


def read_sets(participant_dir: Path) -> list[dict]:
    """The survey data of every set page (set-1.html, ...), checked: clip paths stay in clips/."""
    pages = sorted(participant_dir.glob("set-*.html"), key=lambda p: int(re.sub(r"\D", "", p.stem) or 0))
    if not pages:
        raise InputError("no set-N.html pages (build the study first)", participant_dir)
    out = []
    for page in pages:
        m = DATA_RE.search(page.read_text(encoding="utf-8"))
        if not m:
            raise InputError("no survey data in the page (not a flowreel study page)", page)
        try:
            data = json.loads(m.group(1))
        except ValueError as exc:
            raise InputError(f"invalid survey data: {exc}", page) from None
        for t in data.get("trials", []):
            for k in ("clip", "source"):
                if t.get(k) is not None and not CLIP_RE.match(str(t[k])):
                    raise InputError(f"trial {t.get('id')!r}: {k} {t[k]!r} is not a clips/ file", page)
        out.append(data)
    return out


def export_csv(study_dir: str | Path, out_dir: str | Path) -> dict[str, Any]:
    """Copy the clips and write trials.csv and criteria.csv; returns counts and paths."""
    participant = Path(study_dir) / "participant"
    sets = read_sets(participant)
    out = Path(out_dir)
    if out.resolve() == participant.resolve() or participant.resolve() in out.resolve().parents:
        raise InputError("the export folder must lie outside the participant folder", out)
    (out / "clips").mkdir(parents=True, exist_ok=True)
    rows, clips = [], set()
    for data in sets:
        for pos, t in enumerate(data["trials"], start=1):
            rows.append([data["set"], pos, data["study"], t["id"], t["clip"], t.get("source") or "",
                         t.get("prompt") or "", t.get("source_prompt") or "", "A", "B"])
            clips.update(c for c in (t["clip"], t.get("source")) if c)
    for c in sorted(clips):
        shutil.copyfile(participant / c, out / c)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(TRIAL_FIELDS)
    w.writerows(rows)
    atomic_write_text(out / "trials.csv", buf.getvalue())
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(("criterion", "label", "question", "choices"))
    for c in sets[0]["criteria"]:
        w.writerow((c["id"], c["label"], c["question"], "A|B"))
    atomic_write_text(out / "criteria.csv", buf.getvalue())
    return {"trials": len(rows), "clips": len(clips), "sets": len(sets), "trials_csv": out / "trials.csv",
            "criteria_csv": out / "criteria.csv", "clips_dir": out / "clips"}
