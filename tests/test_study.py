"""User-study packages and analysis: blinding (nothing from the key in the participant folder),
side randomisation checked on decoded pixels, attention checks, statistics on simulated responses
with known answers, the CLI, and the survey page end to end in headless chromium."""

from __future__ import annotations

import csv
import json
import math
import time
from pathlib import Path

import numpy as np
import pytest

from devkit.browser import find_chromium
from devkit.devtools import Chromium
from flowcore.batch import study as S
from flowcore.base.errors import InputError
from flowcore.batch.jobs import parse_job

FPS = 30.0
W, H = 64, 48
OURS, BASE = "zqmethodours", "zqmethodbase"
COLORS = {OURS: (220, 30, 30), BASE: (30, 30, 220), "src": (30, 200, 30)}


def write_h264(path: Path, n: int, color, moving: bool = True) -> Path:
    import imageio_ffmpeg

    w = imageio_ffmpeg.write_frames(str(path), (W, H), fps=FPS, codec="libx264", pix_fmt_out="yuv420p",
                                    macro_block_size=16, output_params=["-metadata", f"title={path.stem}"])
    w.send(None)
    for i in range(n):
        f = np.zeros((H, W, 3), np.uint8)
        f[:] = color
        if moving:
            f[:, (3 * i) % W: (3 * i) % W + 3] = 255  # a white bar sweeping right
        w.send(f)
    w.close()
    return path


def read_frames(path: Path) -> np.ndarray:
    import imageio_ffmpeg

    gen = imageio_ffmpeg.read_frames(str(path))
    meta = next(gen)
    w, h = meta["size"]
    return np.stack([np.frombuffer(b, np.uint8).reshape(h, w, 3) for b in gen])


JOB = f"""
name: zqjob
tasks:
  - {{id: zqsrc-one, kind: import, source: m.bvh, prompt: a person walks, method: zqsource}}
  - {{id: zqsrc-two, kind: import, source: m.bvh, prompt: a person waves, method: zqsource}}
  - {{id: zqsrc-three, kind: import, source: m.bvh, prompt: a person runs, method: zqsource}}
  - {{id: zqours-one, kind: import, source: m.bvh, method: {OURS}}}
  - {{id: zqours-two, kind: import, source: m.bvh, method: {OURS}}}
  - {{id: zqours-three, kind: import, source: m.bvh, method: {OURS}}}
  - {{id: zqbase-one, kind: import, source: m.bvh, method: {BASE}}}
  - {{id: zqbase-two, kind: import, source: m.bvh, method: {BASE}}}
  - {{id: zqbase-three, kind: import, source: m.bvh, method: {BASE}}}
study:
  id: zqstudyid
  title: Motion comparison
  sets: 2
  seed: 7
  items:
    - {{a: zqours-one, b: zqbase-one, source: zqsrc-one, prompt: a person walks sadly}}
    - {{a: zqours-two, b: zqbase-two, source: zqsrc-two, prompt: a person waves angrily, source_prompt: a person waves}}
    - {{a: zqbase-three, b: zqours-three, source: zqsrc-three, prompt: a person runs in a circle}}
"""


class ColorPanel:
    """A stand-in for the motion renderer: one colour per method and a white bar sweeping right."""

    def __init__(self, color, n: int = 24):
        self.color, self.n_frames = color, n

    def frame(self, k: int) -> np.ndarray:
        f = np.zeros((H, W, 3), np.uint8)
        f[:] = self.color
        f[:, (3 * k) % W: (3 * k) % W + 3] = 255
        return f

    def close(self) -> None:
        pass


@pytest.fixture(scope="module")
def package(tmp_path_factory):
    root = tmp_path_factory.mktemp("study")
    (root / "m.bvh").write_text("HIERARCHY\n")
    job = parse_job(JOB, root / "zq.yaml")

    def panels(tid, spec, caption):
        t = job.tasks[tid]
        return ColorPanel(COLORS["src"] if t.method == "zqsource" else COLORS[t.method])

    pkg = S.build_study(job.studies[0], {}, root / "out", panels=panels)
    return job, pkg, S.load_key(pkg.key_path)


def _left_right_colors(clip: Path) -> tuple[tuple, tuple]:
    f = read_frames(clip)[0].astype(int)
    half = (f.shape[1] - S.GAP_PX) // 2
    # sample below the label box and away from the sweeping bar
    left = f[H - 6:H - 2, half - 10:half - 4].reshape(-1, 3).mean(0)
    right = f[H - 6:H - 2, -10:-4].reshape(-1, 3).mean(0)
    return tuple(left), tuple(right)


def _method_of_color(c) -> str:
    r, g, b = c
    return OURS if r > b + 80 else BASE if b > r + 80 else "?"


def test_participant_folder_reveals_nothing_from_the_key(package):
    job, pkg, key = package
    files = [p for p in pkg.participant_dir.rglob("*") if p.is_file()]
    names = {p.relative_to(pkg.participant_dir).as_posix() for p in files}
    assert {"index.html", "set-1.html", "set-2.html", "assets/report.css", "assets/survey.js"} <= names
    assert all(n.startswith("clips/c") and n.endswith(".mp4") for n in names if n.startswith("clips/"))
    forbidden = {OURS, BASE, "zqsource", "zqstudyid", "zqjob", "zq.yaml", "attention", "frozen",
                 "repeat_of", "obvious", "method", "expected"}
    forbidden |= set(job.tasks)
    for p in files:
        blob = p.read_bytes().lower()
        for word in forbidden:
            assert word.encode() not in blob, f"{word!r} found in {p}"
    # The page data per trial carries only neutral fields.
    page = (pkg.participant_dir / "set-1.html").read_text()
    data = json.loads(page.split('id="survey-data">', 1)[1].split("</script>", 1)[0])
    assert set(data) == {"format", "version", "study", "set", "criteria", "trials"}
    assert all(set(t) == {"id", "clip", "source", "prompt", "source_prompt"} for t in data["trials"])
    assert data["study"] == key["token"] and data["study"] != "zqstudyid"
    # ... and the key has everything needed to undo the blinding.
    assert {it["method_a"] for it in key["items"]} == {OURS, BASE}
    assert (pkg.private_dir / "key.json").is_file() and not (pkg.participant_dir / "key.json").exists()


def test_sides_are_randomised_and_match_the_key_in_the_pixels(package):
    job, pkg, key = package
    a_left_per_set = []
    for s in key["sets"]:
        trials = s["trials"]
        kinds = [t["kind"] for t in trials]
        assert kinds.count("item") == 3 and kinds.count("repeat") == 1 and kinds.count("obvious") == 1
        lefts = []
        for t in trials:
            clip = pkg.participant_dir / t["clip"]
            left, right = _left_right_colors(clip)
            if t["kind"] == "obvious":
                continue
            assert _method_of_color(left) == t["left"]["method"], (t, left)
            assert _method_of_color(right) == t["right"]["method"], (t, right)
            if t["kind"] == "item":
                it = next(i for i in key["items"] if i["item"] == t["item"])
                lefts.append((t["item"], t["left"]["task"] == it["a"]))
            if t["source_clip"]:
                src = read_frames(pkg.participant_dir / t["source_clip"])[0].astype(int)
                assert src[..., 1].mean() > src[..., 0].mean() + 80  # the green source clip
        # balanced within a set: 3 items -> 1 or 2 with `a` on the left
        assert 1 <= sum(l for _, l in lefts) <= 2
        a_left_per_set.append(dict(lefts))
        # the repeat shows its original with the sides swapped
        rep = next(t for t in trials if t["kind"] == "repeat")
        orig = next(t for t in trials if t["trial"] == rep["repeat_of"])
        assert trials.index(orig) < trials.index(rep) - 1
        assert rep["left"] == orig["right"] and rep["right"] == orig["left"]
    # the two sets differ in order or sides
    orders = [[t["item"] for t in s["trials"] if t["kind"] == "item"] for s in key["sets"]]
    assert orders[0] != orders[1] or a_left_per_set[0] != a_left_per_set[1]


def test_obvious_pair_is_a_moving_clip_against_its_frozen_first_frame(package):
    _, pkg, key = package
    for s in key["sets"]:
        t = next(t for t in s["trials"] if t["kind"] == "obvious")
        frames = read_frames(pkg.participant_dir / t["clip"]).astype(int)
        half = (frames.shape[2] - S.GAP_PX) // 2
        halves = {"A": frames[:, H // 2:H, :half], "B": frames[:, H // 2:H, half + S.GAP_PX:]}
        motion = {k: np.abs(np.diff(v, axis=0)).mean() for k, v in halves.items()}
        real, frozen = t["expected"], "B" if t["expected"] == "A" else "A"
        assert motion[real] > 5 and motion[frozen] < 0.5, motion
        assert len(frames) == 24


def test_labels_a_and_b_are_drawn_under_the_panels_not_over_them(package):
    _, pkg, key = package
    t = key["sets"][0]["trials"][0]
    f = read_frames(pkg.participant_dir / t["clip"])[0].astype(int)
    assert f.shape[0] > H  # a strip under the panels
    half = (f.shape[1] - S.GAP_PX) // 2
    for x0 in (0, half + S.GAP_PX):
        strip = f[H + 1:, x0 + 4:x0 + half - 4]
        assert strip.max() > 200 and strip.min() < 80  # dark letter on white
        corner = f[2:14, x0 + 8:x0 + 24]  # where the old badge covered the caption: one flat colour now
        assert np.abs(corner - np.median(corner.reshape(-1, 3), axis=0)).max() < 25


def test_method_name_in_participant_text_is_refused(tmp_path):
    (tmp_path / "m.bvh").write_text("HIERARCHY\n")
    job = parse_job(JOB.replace("title: Motion comparison", f"title: {OURS} against the rest"),
                    tmp_path / "zq.yaml")
    with pytest.raises(InputError, match="names the method"):
        S.build_study(job.studies[0], {}, tmp_path / "out")


# ------------------------------------------------------------------------------------------------
# analysis
# ------------------------------------------------------------------------------------------------

def _simulate(key, participant, set_no, prefer_ours, fail=None):
    """Responses as the survey writes them. prefer_ours(item_index, criterion) -> bool."""
    s = key["sets"][set_no - 1]
    answers = []
    for t in s["trials"]:
        for c in key["criteria"]:
            cid = c["id"]
            if t["kind"] == "obvious":
                choice = t["expected"]
                if fail == "obvious" and cid == "quality":
                    choice = "B" if choice == "A" else "A"
            else:
                item = int(t["item"][1:]) - 1
                want = OURS if prefer_ours(item, cid) else BASE
                if t["kind"] == "repeat" and fail == "repeat" and cid == "quality":
                    want = BASE if want == OURS else OURS
                choice = "A" if t["left"]["method"] == want else "B"
            if fail == "skip" and t["kind"] == "repeat":
                continue
            answers.append({"trial": t["trial"], "criterion": cid, "choice": choice, "time_ms": 1000})
    return {"format": S.RESPONSE_FORMAT, "version": 1, "study": key["token"], "set": set_no,
            "participant": participant, "answers": answers}


def _wilson(k, n, z=1.959963984540054):
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z / d * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return c - h, c + h


def _write(tmp, responses):
    paths = []
    for k, r in enumerate(responses):
        p = tmp / f"r{k}.json"
        p.write_text(json.dumps(r))
        paths.append(p)
    return paths


def test_analysis_excludes_failed_attention_and_recovers_known_preferences(package, tmp_path):
    _, _, key = package
    # 20 valid participants: accuracy always ours, preservation ours on items 0 and 1 only,
    # quality ours for even-numbered participants (a 50/50 criterion).
    resp = []
    for p in range(20):
        resp.append(_simulate(key, f"P{p:02d}", 1 + p % 2,
                              lambda i, c, p=p: {"accuracy": True, "preservation": i < 2,
                                                 "quality": p % 2 == 0}[c]))
    resp.append(_simulate(key, "BAD-obvious", 1, lambda i, c: True, fail="obvious"))
    resp.append(_simulate(key, "BAD-repeat", 2, lambda i, c: True, fail="repeat"))
    resp.append(_simulate(key, "BAD-skip", 1, lambda i, c: True, fail="skip"))
    summary = S.analyze(S.load_responses(_write(tmp_path, resp)), key)
    parts = {p["participant"]: p for p in summary["participants"]["list"]}
    assert summary["participants"]["included"] == 20 and summary["participants"]["excluded"] == 3
    assert "frozen" in " ".join(parts["BAD-obvious"]["reasons"])
    assert "inconsistent" in " ".join(parts["BAD-repeat"]["reasons"])
    assert "not answered" in " ".join(parts["BAD-skip"]["reasons"])
    assert all(parts[f"P{p:02d}"]["included"] for p in range(20))

    (cmp,) = summary["comparisons"]
    m1, m2 = cmp["methods"]
    assert {m1, m2} == {OURS, BASE}
    crit = cmp["criteria"]
    n = 20 * 3  # 20 participants x 3 items
    ours_share = {"accuracy": 1.0, "preservation": 2 / 3, "quality": 0.5}
    for c, share in ours_share.items():
        d = crit[c]
        assert d["n"] == n
        assert d["wins"][OURS] == round(share * n)
        assert d["share"][OURS] == pytest.approx(share)
        lo, hi = _wilson(round(share * n), n)
        assert d["ci95"][OURS] == pytest.approx([lo, hi], abs=1e-9)
        assert d["ci95"][BASE] == pytest.approx([1 - hi, 1 - lo], abs=1e-9)
    assert crit["accuracy"]["p_value"] < 1e-15
    assert 0.005 < crit["preservation"]["p_value"] < 0.02
    assert crit["quality"]["p_value"] == pytest.approx(1.0)
    assert cmp["mean_share"][OURS] == pytest.approx((1 + 2 / 3 + 0.5) / 3)
    # per item: item 3 has `a` = baseline, so its A-side share for accuracy is 0
    items = {it["item"]: it for it in summary["items"]}
    assert items["i03"]["criteria"]["accuracy"]["share_a"] == 0.0
    assert items["i01"]["criteria"]["preservation"]["share_a"] == 1.0
    assert items["i03"]["criteria"]["preservation"]["share_a"] == 1.0  # baseline preferred, and a = baseline


def test_csv_responses_give_the_same_summary(package, tmp_path):
    _, _, key = package
    resp = [_simulate(key, f"P{p}", 1 + p % 2, lambda i, c: i != 1) for p in range(6)]
    js = S.analyze(S.load_responses(_write(tmp_path, resp)), key)
    path = tmp_path / "all.csv"
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(S.CSV_FIELDS)
        for r in resp:
            for a in r["answers"]:
                w.writerow([r["study"], r["set"], r["participant"], a["trial"], a["criterion"], a["choice"], 1])
    cs = S.analyze(S.load_responses([path]), key)
    assert cs["comparisons"] == js["comparisons"] and cs["items"] == js["items"]


def test_responses_from_another_study_or_bad_choices_are_errors(package, tmp_path):
    _, _, key = package
    r = _simulate(key, "P", 1, lambda i, c: True)
    bad = dict(r, study="sOTHER")
    with pytest.raises(InputError, match="another study"):
        S.analyze(S.load_responses(_write(tmp_path, [bad])), key)
    r2 = json.loads(json.dumps(r))
    r2["answers"][0]["choice"] = "C"
    with pytest.raises(InputError, match="'A' or 'B'"):
        S.analyze(S.load_responses(_write(tmp_path, [r2])), key)
    r3 = json.loads(json.dumps(r))
    r3["answers"][0]["trial"] = "tnothere"
    with pytest.raises(InputError, match="not in the key"):
        S.analyze(S.load_responses(_write(tmp_path, [r3])), key)


def test_cli_analyze_writes_page_chart_and_json(package, tmp_path):
    from PIL import Image

    from flowcore.cli.main import main

    _, pkg, key = package
    resp = [_simulate(key, f"<b>P{p}</b>", 1 + p % 2, lambda i, c: True) for p in range(4)]
    out = tmp_path / "results"
    rc = main(["study", "analyze", *map(str, _write(tmp_path, resp)), "--key", str(pkg.key_path),
               "--out", str(out)])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["participants"]["included"] == 4
    assert summary["comparisons"][0]["criteria"]["accuracy"]["share"][OURS] == 1.0
    html = (out / "results.html").read_text()
    assert "&lt;b&gt;P0&lt;/b&gt;" in html and "<b>P0</b>" not in html
    im = Image.open(out / "preference.png")
    assert im.format == "PNG" and im.size[0] > 500
    assert main(["study", "analyze", str(tmp_path / "nothing.json"), "--key", str(pkg.key_path),
                 "--out", str(out)]) == 2


# ------------------------------------------------------------------------------------------------
# the survey page, end to end
# ------------------------------------------------------------------------------------------------

@pytest.mark.browser
@pytest.mark.skipif(find_chromium() is None, reason="Debian chromium is not installed")
def test_survey_page_records_answers_and_downloads_json_and_csv(package, tmp_path):
    _, pkg, key = package
    downloads = tmp_path / "dl"
    downloads.mkdir()
    with Chromium() as browser:
        page = browser.open(pkg.participant_dir / "set-1.html", download_dir=downloads)
        assert page.evaluate("document.getElementById('start').disabled") is True
        page.evaluate("""(() => { const i = document.getElementById('pid'); i.value = 'tester "1", =x';
                          i.dispatchEvent(new Event('input')); document.getElementById('start').click(); })()""")
        n = len(key["sets"][0]["trials"])
        for k in range(n):
            page.wait_for(f"document.getElementById('progress').textContent === 'Pair {k + 1} of {n}'")
            page.wait_for("document.getElementById('pair-video').readyState >= 2")
            assert page.evaluate("document.getElementById('next').disabled") is True
            # answer A for every criterion, B for quality on even pairs
            page.evaluate(f"""(() => {{
                for (const fs of document.querySelectorAll('#questions fieldset')) {{
                    const c = fs.dataset.criterion;
                    const v = (c === 'quality' && {k} % 2 === 0) ? 'B' : 'A';
                    fs.querySelector('input[value="' + v + '"]').click();
                }}
                document.getElementById('next').click(); }})()""")
        page.wait_for("!document.getElementById('done').classList.contains('hidden')")
        page.evaluate("document.getElementById('dl-json').click()")
        page.evaluate("document.getElementById('dl-csv').click()")
        end = time.monotonic() + 15
        while time.monotonic() < end and len([p for p in downloads.iterdir() if p.suffix in (".json", ".csv")]) < 2:
            time.sleep(0.1)
        assert page.errors == [], page.errors
    got = sorted(p.name for p in downloads.iterdir())
    assert any(g.endswith(".json") for g in got) and any(g.endswith(".csv") for g in got), got
    js = next(p for p in downloads.iterdir() if p.suffix == ".json")
    cs = next(p for p in downloads.iterdir() if p.suffix == ".csv")
    (rj,) = S.load_responses([js])
    (rc,) = S.load_responses([cs])
    assert rj.participant == 'tester "1", =x' and rj.set == 1
    assert rc.participant == rj.participant
    assert rj.answers == rc.answers
    assert len(rj.answers) == n and all(len(a) == 3 for a in rj.answers.values())
    order = [t["trial"] for t in key["sets"][0]["trials"]]
    for k, tid in enumerate(order):
        assert rj.answers[tid]["quality"] == ("B" if k % 2 == 0 else "A")
        assert rj.answers[tid]["accuracy"] == "A"
