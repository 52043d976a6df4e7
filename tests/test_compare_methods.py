"""jobs/compare-methods.yaml (issue 22): other methods' files (an MDM-style results.npy with 6 samples,
HumanML3D joints, 263-dim features) beside real capture for the same prompts, on one comparison page
(checked in headless Debian Chromium: 6 rows, every video decodes, one colour per method, no script
error) and in a blinded study; and a HumanML3D-joints clip retargeted onto a Mixamo character keeps its
T frames and its feet on the floor.

The fixtures are made from the real capture by the repo's own writers (scripts/make_compare_fixtures.py)
into a temporary folder beside a copy of the real job file (renders shrunk to keep the test short)."""

from __future__ import annotations

import importlib.util
import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from devkit.browser import find_chromium
from flowcore.cli.main import main

torch.set_num_threads(1)
REPO = Path(__file__).resolve().parents[1]
JOB = REPO / "jobs" / "compare-methods.yaml"
needs_chromium = pytest.mark.skipif(find_chromium() is None, reason="Debian chromium is not installed")


def _fixtures_module():
    spec = importlib.util.spec_from_file_location("make_compare_fixtures", REPO / "scripts" / "make_compare_fixtures.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _small_job(tmp: Path, keep_retarget: bool) -> Path:
    """The real job file, renders shrunk (96 px, 5 fps), retarget tasks (which load the model) kept or
    dropped, written beside the generated fixtures."""
    doc = yaml.safe_load(JOB.read_text())
    doc["defaults"]["render"].update({"width": 96, "height": 96, "fps": 5})
    if not keep_retarget:
        doc["tasks"] = [t for t in doc["tasks"] if t["kind"] != "retarget"]
        doc["comparisons"] = [c for c in doc["comparisons"] if c["id"] != "onto-kaya"]
    out = tmp / "compare-methods.yaml"
    out.write_text(yaml.safe_dump(doc, sort_keys=False))
    return out


@pytest.fixture(scope="module")
def fixtures(tmp_path_factory, data_root: Path) -> tuple[Path, dict]:
    tmp = tmp_path_factory.mktemp("cmp")
    man = _fixtures_module().make(data_root, tmp / "compare-methods")
    return tmp, man


@pytest.fixture(scope="module")
def run_out(fixtures, data_root: Path) -> Path:
    tmp, _ = fixtures
    job = _small_job(tmp, keep_retarget=False)
    assert main(["run", str(job), "--data-root", str(data_root), "--out-root", str(tmp / "out"), "--jobs", "1"]) == 0
    return tmp / "out" / "compare-methods"


def test_the_shipped_job_validates_with_the_generated_files(fixtures, data_root: Path, tmp_path: Path,
                                                            capsys: pytest.CaptureFixture) -> None:
    tmp, man = fixtures
    shutil.copy(JOB, tmp / "as-shipped.yaml")
    assert main(["validate", str(tmp / "as-shipped.yaml"), "--data-root", str(data_root)]) == 0
    out = capsys.readouterr().out
    assert "comparison 'methods': 6 row(s) x 4 column(s)" in out and "study 'methods-study': 6 item(s)" in out
    total = sum(f.stat().st_size for f in (tmp / "compare-methods").rglob("*.npy"))
    assert total < 1 << 20  # small enough to ship, but generated (derived from CC BY-NC capture)


def test_mdm_results_become_six_rows_in_chromium(fixtures, run_out: Path) -> None:
    from flowcore.motion.formats import read_motions
    from flowcore.motion.loading import load_motion

    tmp, man = fixtures
    results = tmp / man["methods"]["method-a"]["results"]
    members = read_motions(results)
    assert len(members) == 6
    texts = [m.prompt for m in members]
    run = json.loads((run_out / "run.json").read_text())
    slugs = list(man["prompts"])
    # every method-a task is its sample: cropped to its length, at MDM's 20 fps, prompt = the file's text
    for k, slug in enumerate(slugs):
        m = load_motion(run_out / "tasks" / f"a-{slug}" / "motion.npz")
        assert m.n_frames == man["methods"]["method-a"]["lengths"][k] == members[k].motion.n_frames
        assert m.fps == 20.0
        assert texts[k] == man["prompts"][slug]
    for tid, rec in run["tasks"].items():  # one floor (y = 0) for all: every clip stands on it
        assert rec["status"] == "done" and rec["floor"]["status"] == "ok", (tid, rec["floor"])
    page = run_out / "compare" / "methods.html"
    colors = yaml.safe_load(JOB.read_text())["defaults"]["render"]["colors"]
    from devkit.devtools import Chromium

    blank = run_out / "blank.html"
    blank.write_text("<!doctype html><title>blank</title>")
    with Chromium(timeout_s=120) as browser:
        p = browser.open(blank)
        p.navigate(page.resolve().as_uri(), timeout_s=300)  # 24 videos on a loaded machine: no time bound
        p.wait_for("Array.from(document.querySelectorAll('video')).length === 24 && "
                   "Array.from(document.querySelectorAll('video')).every(v => v.readyState >= 2)", timeout_s=300)
        rows = p.evaluate("""Array.from(document.querySelectorAll('[id^="row-"]')).filter(r => /^row-\\d+$/.test(r.id))
            .map(r => ({id: r.id, videos: r.querySelectorAll('video').length,
                        prompts: Array.from(r.querySelectorAll('.prompt')).map(e => e.textContent),
                        sizes: Array.from(r.querySelectorAll('video')).map(v => [v.videoWidth, v.videoHeight])}))""")
        assert [r["id"] for r in rows] == [f"row-{i}" for i in range(6)]
        for r, text in zip(rows, texts):
            assert r["videos"] == 4 and r["sizes"] == [[96, 96]] * 4, r
            assert r["prompts"] == [text] * 4, r  # the method-a cell shows the sample's own text
        time.sleep(0.2)
        assert p.errors == [], p.errors
    # one colour per method: the saturated pixels of each cell's poster are nearest its method's colour
    import cv2

    def rgb(h: str) -> np.ndarray:
        return np.array([int(h[i:i + 2], 16) for i in (1, 3, 5)], dtype=float)

    methods = ["method-a", "method-b", "method-c"]
    html = page.read_text()
    for k, slug in enumerate(slugs):
        for col, method in enumerate(methods, start=1):
            posters = sorted((run_out / "compare" / "methods").glob(f"r{k}-c{col}-*.png"))
            assert len(posters) == 1 and posters[0].name in html
            img = cv2.cvtColor(cv2.imread(str(posters[0])), cv2.COLOR_BGR2RGB).astype(float)
            hsv = cv2.cvtColor(img.astype(np.uint8), cv2.COLOR_RGB2HSV)
            sat = (hsv[..., 1] > 60) & (hsv[..., 2] > 60)  # the grey floor, sky and shadows are below 60
            assert sat.sum() > 50, (slug, method)  # the figure is there (100..330 px measured at 96 px)
            mean = img[sat].mean(axis=0) / np.linalg.norm(img[sat].mean(axis=0))
            near = max(methods, key=lambda mm: float(mean @ (rgb(colors[mm]) / np.linalg.norm(rgb(colors[mm])))))
            assert near == method, (slug, method, near)
        capture = sorted((run_out / "compare" / "methods").glob(f"r{k}-c0-*.png"))[0]  # black: no colour
        hsv = cv2.cvtColor(cv2.imread(str(capture)), cv2.COLOR_BGR2HSV)
        assert ((hsv[..., 1] > 60) & (hsv[..., 2] > 60)).sum() < 20, slug  # only the yellow contact marks


def test_study_is_blind(run_out: Path) -> None:
    sdir = run_out / "study" / "methods-study"
    key = json.loads((sdir / "private" / "key.json").read_text())
    assert len(key["sets"]) == 2
    words = ("method-a", "method-b", "method-c", "capture", "mdm", "humanml3d", "results.npy", "a-walk", "cap-")
    for f in (sdir / "participant").rglob("*"):
        if f.is_file() and f.suffix in (".html", ".json", ".js", ".txt"):
            text = f.read_text(errors="replace").lower()
            assert not [w for w in words if w in text], f


def _floor_bounds_cm(source_floor_cm: float, ratio: float) -> tuple[float, float]:
    """Where a retarget's feet may stand (median lowest foot joint on contact frames, cm): the floor step
    puts the target's feet where the source's stand times the hip-height ratio (docs/JOBS.md), so at
    source x ratio (the source's joint centres sit that far above the sole: ~5 cm for SMPL-22 joints of
    capture); +-2 cm for the model's own output and the 0.5 s smoothing of the floor correction
    (grounding.FLOOR_SMOOTH_S), and never lower than the floor check's -1 cm (grounding.FLOOR_BELOW_CM)."""
    from flowcore.motion.grounding import FLOOR_BELOW_CM

    expected = source_floor_cm * ratio
    return max(FLOOR_BELOW_CM, expected - 2.0), expected + 2.0


def test_humanml3d_joints_onto_a_mixamo_character_keep_frames_and_floor(fixtures, data_root: Path,
                                                                       tmp_path: Path) -> None:
    """Through a job (the flow model and the copy_floor baseline) and the CLI: T frames at 20 fps in,
    T frames at 20 fps out, and the feet on the floor (median lowest foot joint on contact frames within
    the bounds derived in _floor_bounds_cm, never under the floor by more than 1 cm)."""
    from flowcore.motion.grounding import floor_check
    from flowcore.motion.loading import load_motion

    tmp, man = fixtures
    src = tmp / man["methods"]["method-b"]["files"]["walk"]
    T = np.load(src).shape[0]
    kaya = data_root / "mixamo" / "Kaya"
    if not kaya.is_dir():
        pytest.skip(f"Mixamo character folder {kaya} absent")
    job = tmp_path / "onto.yaml"
    job.write_text(f"""
name: onto
defaults:
  render: {{width: 64, height: 64, fps: 5, filmstrip: 0, video: false}}
tasks:
  - {{id: b-walk, kind: import, source: "{src}", format: humanml3d, prompt: a person walks forward}}
  - {{id: flow, kind: retarget, source: b-walk, target_skeleton: "{kaya}"}}
  - {{id: copy, kind: retarget, source: b-walk, target_skeleton: "{kaya}", method: copy_floor}}
""")
    assert main(["run", str(job), "--data-root", str(data_root), "--out-root", str(tmp_path / "out"), "--jobs", "1"]) == 0
    out = tmp_path / "out" / "onto" / "tasks"
    srcm = load_motion(out / "b-walk" / "motion.npz")
    assert srcm.n_frames == T and srcm.fps == 20.0
    sfloor = floor_check(srcm.positions(), srcm.contacts, srcm.skeleton.contact_joints())["offset_cm"]
    results = {}
    for tid in ("flow", "copy"):
        for name in ("motion.npz", "motion.bvh"):
            m = load_motion(out / tid / name, topology="flowreel22")
            results[(tid, name)] = (m.n_frames, m.fps)
        m = load_motion(out / tid / "motion.npz")
        ratio = m.skeleton.hip_height() / srcm.skeleton.hip_height()
        fl = floor_check(m.positions(), m.contacts, m.skeleton.contact_joints())
        lo, hi = _floor_bounds_cm(sfloor, ratio)
        lowest = float(m.positions()[:, m.skeleton.contact_joints(), 1].min())
        print(f"floor {tid}: {fl['offset_cm']} cm on contacts, lowest {lowest:.2f} cm (source {sfloor} cm, "
              f"hip ratio {ratio:.3f}, bounds {lo:.2f}..{hi:.2f} cm)")
        assert lo <= fl["offset_cm"] <= hi, (tid, fl, sfloor, lo, hi)
        assert lowest >= lo - 2.0, (tid, lowest)  # no frame sinks through the floor either
    assert all(v == (T, 20.0) for v in results.values()), results
    # the CLI: the same clip, the same frames
    cli = tmp_path / "cli"
    assert main(["retarget", "--source", str(src), "--target-skeleton", str(kaya), "--method", "copy_floor",
                 "--out", str(cli)]) == 0
    m = load_motion(cli / "motion.npz")
    assert (m.n_frames, m.fps) == (T, 20.0)
