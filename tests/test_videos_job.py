"""`videos:` in a job file: validation with file:line, a tiny real job (real mocap imports, the real
renderer, real ffmpeg) whose run ends with its video (chapters, run.json, index page block, the
comparison's labels, OCR of the title card and a caption), `flowreel video` after one caption
changed (one section encoded, from the records' counters), anonymous mode end to end, and the
example jobs/supplementary.yaml."""

from __future__ import annotations

import getpass
import json
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flowcore.base.errors import FlowreelError

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

WALK = "${data_root}/bandai2/data/dataset-2_walk_normal_001.bvh.gz"
RUN = "${data_root}/mixamo/Kaya/Running.bvh.gz"
TITLE = "Unified conditional flow"
CAPTION = "Walking beside running"


def job_text(caption: str = CAPTION, anonymous: bool = False, extra_video: str = "") -> str:
    return f"""
name: vj
title: Tiny video job
defaults:
  render: {{width: 96, height: 96, filmstrip: 0, shadows: false, fps: 15}}
tasks:
  - {{id: walk, kind: import, source: "{WALK}", prompt: a person walks, seconds: 1}}
  - {{id: run, kind: import, source: "{RUN}", prompt: a person runs, seconds: 1, method: mixamo}}
  - {{id: crop, kind: import, source: "{WALK}", seconds: 1, sweep: {{start: [0.0, 1.0]}}}}
  - {{id: tall, kind: retarget, method: copy, source: walk, target_skeleton: tall}}
comparisons:
  - id: both
    title: Walk and run
    columns: [Walk, Run]
    rows:
      - [walk, run]
videos:
  - id: supp
    size: [480, 270]
    fps: 15
    max_mb: 2
    anonymous: {str(anonymous).lower()}
    sections:
      - {{kind: title, text: "{TITLE}", subtitle: "Supplementary video", seconds: 1}}
      - {{kind: comparison, comparison: both, caption: "{caption}"}}
      - {{kind: sweep, task: crop, caption: "Two crops of one walk"}}
      - {{kind: gallery, task: walk, targets: [tall], caption: "One motion, two bodies"}}
      - {{kind: clip, task: run, seconds: 0.6}}
{extra_video}
"""


def write_job(d: Path, text: str) -> Path:
    p = d / "vj.yaml"
    p.write_text(text)
    return p


# --------------------------------------------------------------------------------------------------
# Validation (no data needed beyond the files the tasks name)
# --------------------------------------------------------------------------------------------------

BAD = [  # (edit of the job text, text on the line the error names, what it says)
    (lambda t: t.replace("comparison: both,", "comparison: bothh,"), "bothh", "unknown comparison 'bothh' (did you mean 'both'?)"),
    (lambda t: t.replace("size: [480, 270]", "size: [481, 270]"), "size:", "width 481 is odd"),
    (lambda t: t.replace("task: crop,", "task: cropp,"), "cropp", "unknown task id 'cropp'"),
    (lambda t: t.replace("task: run, seconds: 0.6", "task: run, text: hi"), "text: hi", "'text' is not a key of a 'clip' section"),
    (lambda t: t.replace("    max_mb: 2\n", "    max_mb: 2\n    maxmb: 3\n"), "maxmb", "unknown key 'maxmb' (did you mean 'max_mb'?)"),
    (lambda t: t.replace("max_mb: 2", "max_mb: 0.001").replace("seconds: 1}", "seconds: 60}"), "kind: title",
     "longer than max_mb 0.001 allows"),
    (lambda t: t.replace("task: run, seconds: 0.6", "task: crop"), "kind: clip", "a clip shows one"),
    (lambda t: t.replace("kind: sweep, task: crop", "kind: sweep, task: walk"), "kind: sweep", "is one task, not a sweep"),
]


@pytest.mark.data
@pytest.mark.parametrize("edit,marker,message", BAD)
def test_validation_names_file_line_and_problem(tmp_path, data_root, edit, marker, message):
    from flowcore.batch.jobs import load_job
    from flowcore.batch.videos import plan_job_videos

    text = edit(job_text())
    line = next(i for i, ln in enumerate(text.splitlines(), 1) if marker in ln and not ln.lstrip().startswith("- {id"))
    p = write_job(tmp_path, text)
    with pytest.raises(FlowreelError) as ei:
        plan_job_videos(load_job(p, data_root=data_root))
    text = str(ei.value)
    assert text.startswith(f"{p}:{line}:") and message in text, text


@pytest.mark.data
def test_anonymous_refuses_names_and_paths(tmp_path, data_root):
    from flowcore.batch.jobs import load_job
    from flowcore.batch.videos import identifying, plan_job_videos

    from flowcore.batch.videos import GENERIC_NAMES

    cases = [("see /home/x/clip.bvh", "a path"), ("from walk_001.bvh.gz", "a file name")]
    user, host = getpass.getuser(), socket.gethostname().split(".")[0]
    cases += [(f"made by {user}", "the user name")] if user.lower() not in GENERIC_NAMES else []
    cases += [(f"rendered on {host}", "the host name")] if host.lower() not in GENERIC_NAMES else []
    for bad, found in cases:
        p = write_job(tmp_path, job_text(caption=bad, anonymous=True))
        with pytest.raises(FlowreelError) as ei:
            plan_job_videos(load_job(p, data_root=data_root))
        line = next(i for i, ln in enumerate(job_text(caption=bad).splitlines(), 1) if bad in ln)
        assert f"{p}:{line}:" in str(ei.value) and found in str(ei.value), str(ei.value)
    assert identifying("Ours vs. baselines (A/B), root trajectory") is None


@pytest.mark.data
def test_example_supplementary_job_plans_its_videos(data_root):
    from flowcore.batch.jobs import load_job
    from flowcore.batch.videos import plan_job_videos

    job = load_job(REPO / "jobs" / "supplementary.yaml", data_root=data_root)
    videos = plan_job_videos(job)
    assert videos and {s.kind for v in videos for s in v.sections} == {"title", "text", "comparison", "sweep",
                                                                        "gallery", "clip"}
    assert any(v.anonymous for v in videos)


def test_demo_job_ends_with_a_short_video():
    """jobs/demo.yaml (the README's first command) plans one short video: a title card and two of
    its comparisons, at 720p, far inside its budget, so the demo stays quick."""
    from flowcore.batch.jobs import load_job
    from flowcore.batch.videos import plan_job_videos

    job = load_job(REPO / "jobs" / "demo.yaml")
    (v,) = plan_job_videos(job)
    assert v.id == "demo" and (v.width, v.height) == (1280, 720)
    assert [s.kind for s in v.sections] == ["title", "comparison", "comparison"]
    assert [s.comparison for s in v.sections[1:]] == ["overview", "retarget-vs-copy"]
    assert [len(s.cells) for s in v.sections[1:]] == [4, 3] and not v.anonymous


# --------------------------------------------------------------------------------------------------
# A real run
# --------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def run_out(tmp_path_factory, data_root):
    from renderer.backend import available_platforms

    if not available_platforms():
        pytest.skip("no off-screen OpenGL (EGL/OSMesa)")
    from flowcore.batch.jobs import load_job
    from flowcore.batch.runner import Runner, default_executor

    d = tmp_path_factory.mktemp("vjob")
    p = write_job(d, job_text())
    job = load_job(p, data_root=data_root)
    res = Runner(job, d / "out", default_executor(), progress=False).run()
    assert res.ok
    return d, p, res.out_dir


def frames_of(mp4: Path) -> list[np.ndarray]:
    from renderer.encode import read_video_frames

    return list(read_video_frames(mp4))


def ocr(img: np.ndarray) -> str:
    from PIL import Image

    g = Image.fromarray(img).convert("L")
    g = g.resize((g.width * 3, g.height * 3), Image.LANCZOS)
    import io

    b = io.BytesIO()
    g.save(b, format="PNG")
    return subprocess.run([shutil.which("tesseract"), "stdin", "stdout", "--psm", "6"], input=b.getvalue(),
                          capture_output=True).stdout.decode("utf-8", "replace")


@pytest.mark.data
@pytest.mark.gl
def test_run_ends_with_the_video(run_out):
    from renderer.encode import probe_video
    from renderer.video_compose_encode import read_ffmetadata

    d, _, out = run_out
    mp4 = out / "videos" / "supp.mp4"
    info = probe_video(mp4)
    man = json.loads((out / "run.json").read_text())
    rec = man["videos"]["supp"]
    assert rec["status"] == "done" and rec["bytes"] == mp4.stat().st_size <= 2e6 and rec["kbps"] > 0
    # 1 s title, 1 s clips (15 frames at 15 fps) in the media sections, 0.6 s clip
    assert info["frames"] == 15 + 15 + 15 + 15 + 9 == rec["frames"]
    _, chapters = read_ffmetadata(mp4)
    assert [c["title"] for c in chapters] == [TITLE, "Walk and run", "crop: start sweep",
                                              "One motion, several characters", "run"]
    assert [round(c["start"], 3) for c in chapters] == [0.0, 1.0, 2.0, 3.0, 4.0]
    html = (out / "index.html").read_text()
    assert 'src="videos/supp.mp4"' in html and 'kind="chapters"' in html and 'data-start="2.000"' in html
    assert (out / "assets" / "video_chapters.js").is_file()
    for f in ("supp.vtt", "supp.chapters.vtt", "supp.poster.png", "supp.contact.png"):
        assert (out / "videos" / f).is_file()


@pytest.mark.data
@pytest.mark.gl
@pytest.mark.skipif(shutil.which("tesseract") is None, reason="tesseract not installed (apt-get install tesseract-ocr)")
def test_ocr_of_title_card_and_caption(run_out):
    _, _, out = run_out
    frames = frames_of(out / "videos" / "supp.mp4")
    title = ocr(frames[7]).lower()
    assert all(w in title for w in ("unified", "conditional", "flow")), title
    grid = ocr(frames[22]).lower()
    assert "walking" in grid and "running" in grid, grid  # the burned-in caption
    assert "walk" in grid and "run" in grid  # the comparison's column labels


@pytest.mark.data
@pytest.mark.gl
def test_flowreel_video_after_a_caption_change_encodes_one_section(run_out, data_root):
    from flowcore.cli.main import main

    d, p, out = run_out
    sections = out / "videos" / "sections"
    before = {f.name: f.stat().st_mtime_ns for f in sections.glob("*.mp4")}
    p.write_text(job_text(caption="Walking next to running"))
    assert main(["video", str(p), "--out-root", str(d / "out"), "--data-root", str(data_root)]) == 0
    rec = json.loads((out / "videos" / "supp.json").read_text())
    assert rec["encoded"] == 1 and rec["encoded_sections"] == [1] and rec["reused"] == 4 and rec["joined"]
    after = {f.name: f.stat().st_mtime_ns for f in sections.glob("*.mp4")}
    assert len(set(before) - set(after)) == 1 and len(set(after) - set(before)) == 1  # old one pruned
    assert all(after[k] == v for k, v in before.items() if k in after)
    assert json.loads((out / "run.json").read_text())["videos"]["supp"]["sections"][1]["key"] == \
        rec["sections"][1]["key"]
    assert "Walking next to running" in (out / "videos" / "supp.vtt").read_text()
    with pytest.raises(FlowreelError, match="no video 'nope'"):
        from flowcore.batch.jobs import load_job
        from flowcore.batch.layout import Layout
        from flowcore.batch.manifest import TaskRecord
        from flowcore.batch.planning import code_versions
        from flowcore.batch.videos import build_job_videos

        job = load_job(p, data_root=data_root)
        build_job_videos(job, Layout(out), {t: TaskRecord(t) for t in job.tasks}, code_versions(), only=["nope"])


@pytest.mark.data
@pytest.mark.gl
def test_anonymous_video_names_nobody(run_out, data_root):
    """Anonymous: no user, host or path in the file's bytes, tags, VTT, or any frame's OCR."""
    from flowcore.cli.main import main
    from renderer.video_compose_encode import stored_tags

    d, p, out = run_out
    p.write_text(job_text(anonymous=True))
    assert main(["video", str(p), "--out-root", str(d / "out"), "--data-root", str(data_root)]) == 0
    mp4 = out / "videos" / "supp.mp4"
    fmt = stored_tags(mp4).get("format", {})
    assert "title" not in fmt and "comment" not in fmt and "encoder" not in fmt, fmt
    names = [n for n in {getpass.getuser(), socket.gethostname().split(".")[0]} if len(n) >= 3]
    data = mp4.read_bytes()
    texts = [(out / "videos" / "supp.vtt").read_text(), (out / "videos" / "supp.chapters.vtt").read_text()]
    for bad in names + [str(d), str(REPO), "vj.yaml", "Tiny video job", "Lavf"]:
        assert bad.encode() not in data, bad
        assert all(bad not in t for t in texts), bad
    if shutil.which("tesseract"):
        frames = frames_of(mp4)
        from PIL import Image

        sheet = np.asarray(Image.open(out / "videos" / "supp.contact.png").convert("RGB"))
        seen = " ".join(ocr(f) for f in frames[::4] + [sheet]).lower()
        for bad in names:
            assert bad.lower() not in seen.split(), bad
        assert "/" + "tmp" not in seen and "yaml" not in seen
