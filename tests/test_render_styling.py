"""Job-level render styling (`render:` in defaults, tasks and comparisons), posters that show the
frame the page's scrubber and counter start at, `flowreel render` captions from the stored prompt,
and `--render` on the model commands. Renders are tiny (128 px, 10 frames) and checked on decoded
pixels."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flowcore.base.errors import JobError
from flowcore.batch.jobs import OKABE_ITO, load_job, method_colors
from flowcore.batch.execution import Executor
from flowcore.batch.layout import Layout
from flowcore.batch.rendering import render_task
from flowcore.batch.runner import Runner

REPO = Path(__file__).parents[1]
WALK = "${data_root}/bandai2/data/dataset-2_walk_normal_001.bvh.gz"
IMPORT = f'kind: import, source: "{WALK}", prompt: a person walks, seconds: 1, label: walk'

JOB = f"""
name: st
defaults:
  render: {{width: 128, height: 128, fps: 10, filmstrip: 0, shadows: false}}
tasks:
  - {{id: stick, {IMPORT}}}
  - {{id: manq, {IMPORT}, render: {{style: mannequin}}}}
  - {{id: nocap, {IMPORT}, render: {{caption: none}}}}
  - {{id: mid, {IMPORT}, render: {{poster_frame: middle}}}}
comparisons:
  - id: first
    camera: per-clip
    rows: [[stick, manq]]
  - id: styled
    camera: per-clip
    render: {{poster_frame: middle, colors: {{reference: "#D55E00"}}}}
    rows: [[stick, nocap]]
"""


def _img(path: Path) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(path).convert("RGB")).astype(int)


def _frames(path: Path) -> np.ndarray:
    import imageio_ffmpeg

    gen = imageio_ffmpeg.read_frames(str(path))
    meta = next(gen)
    w, h = meta["size"]
    return np.stack([np.frombuffer(b, np.uint8).reshape(h, w, 3) for b in gen]).astype(int)


def _mad(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).mean())


def _nearest_frame(img: np.ndarray, frames: np.ndarray) -> int:
    """The decoded video frame a poster is closest to (H.264 noise is well below a frame's motion)."""
    d = [_mad(img, f) for f in frames]
    k = int(np.argmin(d))
    assert sorted(d)[1] > 1.15 * d[k], d  # and clearly so
    return k


def _write_job(tmp: Path, text: str) -> Path:
    p = tmp / "st.yaml"
    p.write_text(text)
    return p


@pytest.fixture(scope="module")
def run_out(tmp_path_factory, data_root, gl):
    tmp = tmp_path_factory.mktemp("styling")
    job = load_job(_write_job(tmp, JOB), data_root=data_root)
    ex = Executor(model={}, checkpoint_id=lambda m: "test", render=render_task)
    res = Runner(job, tmp / "out", ex, progress=False).run()
    assert res.ok, {k: (r.status, r.error) for k, r in res.records.items()}
    return job, tmp, Layout(tmp / "out" / "st")


# -- schema ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("render, where, words", [
    ("{style: blob}", 16, "style"),
    ("{colour: red}", 16, "colour"),
    ("{poster_frame: -1}", 16, "poster_frame"),
    ("{poster_frame: last}", 16, "poster_frame"),
    ("{colors: {ours: notacolour}}", 16, "colour"),
    ("{camera: spin}", 16, "camera"),
    ("{elevation: 95}", 16, "elevation"),
    ("{caption: title}", 16, "caption"),
])
def test_bad_render_keys_name_file_line_and_column(tmp_path, render, where, words):
    text = f"tasks:\n  - {{id: a, kind: generate, prompt: x, render: {render}}}\n"
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(JobError) as ei:
        load_job(p)
    msg = str(ei.value)
    assert re.match(rf"^{re.escape(str(p))}:2:\d+: ", msg), msg
    assert words in msg, msg


def test_comparison_render_refuses_task_keys(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("tasks:\n  - {id: a, kind: generate, prompt: x}\ncomparisons:\n"
                 "  - {id: c, rows: [[a]], render: {filmstrip: 2}}\n")
    with pytest.raises(JobError) as ei:
        load_job(p)
    assert ":4:" in str(ei.value) and "task key" in str(ei.value)


def test_method_colours_default_to_okabe_ito_and_are_one_per_method(tmp_path):
    assert method_colors(["reference", "ours", "copy"], {}) == {
        "ours": OKABE_ITO[0], "reference": OKABE_ITO[1], "copy": OKABE_ITO[2]}
    p = tmp_path / "m.yaml"
    p.write_text("defaults:\n  render: {colors: {copy: '#112233'}}\ntasks:\n"
                 "  - {id: a, kind: generate, prompt: x}\n"
                 "  - {id: b, kind: generate, prompt: y, method: baseline}\n"
                 "  - {id: c, kind: generate, prompt: z, method: baseline}\n"
                 "  - {id: d, kind: generate, prompt: w, method: copy}\n"
                 "  - {id: e, kind: generate, prompt: v, render: {color: tab:red}}\n")
    job = load_job(p)
    col = {t: job.tasks[t].render["color"] for t in "abcde"}
    assert col["a"] == OKABE_ITO[0] and col["b"] == col["c"] == OKABE_ITO[1]
    assert col["d"] == "#112233" and col["e"] == "tab:red"
    assert "colors" not in job.tasks["a"].render  # resolved into one colour (part of the render key)


def test_every_render_setting_enters_the_render_key(tmp_path):
    p = tmp_path / "k.yaml"
    p.write_text("tasks:\n  - {id: a, kind: generate, prompt: x}\n")
    job = load_job(p)
    r = Runner(job, tmp_path / "out", Executor(model={}, checkpoint_id=lambda m: "x"), progress=False)
    t = job.tasks["a"]
    base = r.render_key(t, "m")
    changes = {"style": "mannequin", "color": "#000000", "azimuth": 90.0, "elevation": 40.0, "distance": 400.0,
               "camera": "orbit", "labels": False, "caption": "none", "counter": False, "poster_frame": "middle",
               "width": 256, "fps": 24.0, "shadows": False, "floor": False}
    keys = {base}
    for k, v in changes.items():
        keys.add(r.render_key(t, "m", {**t.render, k: v}))
    assert len(keys) == len(changes) + 1


def test_job_caption_and_colours_never_reach_study_clips():
    from flowcore.batch import study as S
    from flowcore.batch.jobs import RenderSpec

    job = RenderSpec(caption="label", labels=True, colors={"ours": "#ff0000"}, style="mannequin").model_dump()
    spec = S.study_render_spec(job, {})
    assert spec["caption"] == "none" and not {"colors", "labels", "style", "color"} & set(spec)
    assert S.study_render_spec(job, {"caption": "prompt"})["caption"] == "prompt"


# -- runs --------------------------------------------------------------------------------------------
def test_mannequin_poster_differs_from_stick(run_out):
    _, _, lay = run_out
    stick, manq = _img(lay.poster("stick")), _img(lay.poster("manq"))
    assert stick.shape == manq.shape == (128, 128, 3)
    diff = np.abs(stick - manq).sum(axis=-1) > 30
    assert diff.sum() > 150, diff.sum()  # a body, not a stick figure


def test_caption_none_differs_from_prompt_only_in_the_caption_region(run_out):
    _, _, lay = run_out
    a, b = _img(lay.poster("stick")), _img(lay.poster("nocap"))
    rows = np.nonzero((np.abs(a - b).sum(axis=-1) > 0).any(axis=1))[0]
    assert len(rows) > 3, "the caption was not drawn"
    assert rows.max() < 0.35 * a.shape[0], rows  # the caption band (3 wrapped lines at 128 px); the rest
    # (figure, floor, label) is identical
    # and in the decoded video frames (H.264 noise aside: the encoder spends its bits differently)
    va, vb = _frames(lay.video("stick")), _frames(lay.video("nocap"))
    h = va.shape[1]
    low, top = _mad(va[:, int(0.35 * h):], vb[:, int(0.35 * h):]), _mad(va[:, :int(0.3 * h)], vb[:, :int(0.3 * h)])
    assert low < 2.0 and top > 3 * low, (low, top)


def test_posters_show_the_frame_the_page_starts_at(run_out):
    _, _, lay = run_out
    frames = _frames(lay.video("stick"))
    n = len(frames)
    assert n == 10
    first, mid = _img(lay.poster("stick")), _img(lay.poster("mid"))
    assert _nearest_frame(first, frames) == 0
    assert _nearest_frame(mid, frames) == n // 2 == 5
    html = lay.compare_page("first").read_text()
    assert 'data-start="0"' in html and 'class="scrub" min="0" max="9" step="1" value="0"' in html
    assert "frame 1 / 10</span>" in html  # numbered like the counter drawn in the video (" 1 / 10")
    data = json.loads(html.split('id="flowreel-data">', 1)[1].split("</script>", 1)[0])
    assert data["rows"][0]["start"] == 0
    assert 'poster="../tasks/stick/poster.png"' in html and 'poster="../tasks/manq/poster.png"' in html


def test_comparison_render_restyles_its_cells_and_starts_at_its_poster_frame(run_out):
    _, _, lay = run_out
    page = lay.compare_page("styled")
    html = page.read_text()
    assert 'data-start="5"' in html and 'value="5"' in html and "frame 6 / 10</span>" in html
    videos = re.findall(r'<video class="sync" src="([^"]+)" poster="([^"]+)"', html)
    assert len(videos) == 2 and all(v.startswith("styled/r0-c") for v, _ in videos), videos
    v0, p0 = (page.parent / x for x in videos[0])
    frames, poster = _frames(v0), _img(p0)
    assert _nearest_frame(poster, frames) == 5

    def vermillion(img):  # #D55E00 lit: red high, green well below it, no blue
        return int(((img[..., 0] > 120) & (img[..., 1] < 0.62 * img[..., 0]) & (img[..., 2] < 60)).sum())

    assert vermillion(poster) > 40 > vermillion(_img(lay.poster("mid")))  # own colour: Okabe-Ito orange


def test_second_run_reuses_every_render(run_out, data_root):
    job, tmp, lay = run_out
    styled = sorted(p.name for p in (lay.root / "compare" / "styled").iterdir())
    stamp = {p: p.stat().st_mtime_ns for p in (lay.root / "compare" / "styled").iterdir()}
    ex = Executor(model={}, checkpoint_id=lambda m: "test", render=render_task)
    res = Runner(load_job(tmp / "st.yaml", data_root=data_root), tmp / "out", ex, progress=False).run()
    assert {r.status for r in res.records.values()} == {"cached"}
    assert sorted(p.name for p in (lay.root / "compare" / "styled").iterdir()) == styled
    assert all(p.stat().st_mtime_ns == m for p, m in stamp.items())


# -- commands ----------------------------------------------------------------------------------------
def flowreel(*args: str, cwd: Path = REPO) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "flowcore", *args], capture_output=True, text=True, timeout=600,
                          cwd=cwd, env=dict(os.environ))


@pytest.fixture(scope="module")
def prompted_npz(tmp_path_factory, data_root) -> Path:
    from flowcore.motion.motion import save_motion
    from flowcore.motion.loading import load_motion

    m = load_motion(data_root / "bandai2" / "data" / "dataset-2_walk_normal_001.bvh.gz")
    m = m.cropped(0.0, 0.4)
    m.meta["prompt"] = "a person walks slowly"
    d = tmp_path_factory.mktemp("npz") / "generate-a-person-walks"
    d.mkdir()
    save_motion(m, d / "motion.npz")
    return d / "motion.npz"


@pytest.mark.gl
def test_render_captions_with_the_stored_prompt_and_thumbnail_needs_no_value(prompted_npz, tmp_path, gl):
    outs = {}
    for name, extra in (("stored", []), ("given", ["--caption", "a person walks slowly"]),
                        ("none", ["--no-caption"])):
        d = tmp_path / name
        r = flowreel("render", str(prompted_npz), "--out", str(d), "--size", "128", "--frames", "0:6", "--poster",
                     "--poster-frame", "first", "--no-shadows", "--quiet", *(["--thumbnail"] if name == "stored" else []),
                     *extra)
        assert r.returncode == 0, r.stderr
        outs[name] = _img(d / "motion.poster.png")
    assert (tmp_path / "stored" / "motion.gif").is_file()  # --thumbnail without a value = gif
    assert np.array_equal(outs["stored"], outs["given"])  # the stored prompt is the caption
    rows = np.nonzero((np.abs(outs["stored"] - outs["none"]).sum(axis=-1) > 0).any(axis=1))[0]
    assert len(rows) > 3 and rows.max() < 0.35 * 128, rows
    man = json.loads((tmp_path / "stored" / "render.json").read_text())
    assert any(o["kind"] == "thumbnail" for o in man["outputs"])


def test_render_help_examples_parse():
    from flowcore.cli.main import build_parser

    doc = __import__("flowcore.cli.render", fromlist=["x"]).__doc__
    lines = [ln.strip().split("#")[0].split() for ln in doc.splitlines() if ln.strip().startswith("flowreel render")]
    assert len(lines) >= 5
    parser = build_parser()
    for argv in lines:
        args = parser.parse_args(argv[1:])
        assert args.func is not None


@pytest.mark.gl
def test_retarget_render_writes_the_video_beside_the_motion(tmp_path, data_root, gl):
    from renderer.encode import probe_video

    src = data_root / "bandai2" / "data" / "dataset-2_walk_normal_001.bvh.gz"
    out = tmp_path / "rt"
    r = flowreel("retarget", "--source", str(src), "--seconds", "0.5", "--target-skeleton", "child",
                 "--method", "copy", "--out", str(out), "--render")
    assert r.returncode == 0, r.stderr
    for name in ("motion.npz", "motion.bvh", "video.mp4", "poster.png", "manifest.json"):
        assert (out / name).is_file(), name
    assert probe_video(out / "video.mp4")["width"] == 512
    assert str(out / "video.mp4") in r.stdout and "view: xdg-open" in r.stdout
    man = json.loads((out / "manifest.json").read_text())
    assert man["outputs"][0]["video"] == "video.mp4" and man["outputs"][0]["poster"] == "poster.png"


def test_mesh_style_needs_a_mesh_file(tmp_path):
    for render, words in (("{style: mesh}", "go together"), ("{mesh: body.obj}", "go together"),
                          ("{style: mesh, mesh: nothere.obj}", "not found"),
                          ("{style: mesh, mesh: body.txt}", "expected a")):
        p = tmp_path / "m.yaml"
        p.write_text(f"tasks:\n  - {{id: a, kind: generate, prompt: x, render: {render}}}\n")
        with pytest.raises(JobError) as ei:
            load_job(p)
        assert f"{p}:2:" in str(ei.value) and words in str(ei.value), str(ei.value)


def test_mesh_style_skins_the_mesh_to_the_motion(tmp_path, data_root, gl):
    from flowcore.batch.character import motion_to_character
    from flowcore.cli.render import load_motion_checked
    from renderer.skinning import mannequin_mesh

    src = data_root / "bandai2" / "data" / "dataset-2_walk_normal_001.bvh.gz"
    ch = motion_to_character(load_motion_checked(str(src)))
    mannequin_mesh(ch.rest_positions, ch.parents, ch.joint_names, ch.side_labels(),
                   float(np.ptp(ch.rest_positions[:, 1]))).export(tmp_path / "body.obj")
    job_text = f"""
name: me
defaults:
  render: {{width: 128, height: 128, fps: 10, filmstrip: 0, shadows: false, caption: none, labels: false}}
tasks:
  - {{id: stick, {IMPORT}}}
  - {{id: mesh, {IMPORT}, render: {{style: mesh, mesh: body.obj}}}}
"""
    job = load_job(_write_job(tmp_path, job_text), data_root=data_root)
    assert job.tasks["mesh"].render["mesh"] == str(tmp_path / "body.obj")
    ex = Executor(model={}, checkpoint_id=lambda m: "test", render=render_task)
    runner = Runner(job, tmp_path / "out", ex, progress=False)
    res = runner.run()
    assert res.ok, {k: (r.status, r.error) for k, r in res.records.items()}
    lay = Layout(tmp_path / "out" / "me")
    stick, mesh = _img(lay.poster("stick")), _img(lay.poster("mesh"))
    assert (np.abs(stick - mesh).sum(axis=-1) > 30).sum() > 150
    key = runner.render_key(job.tasks["mesh"], "m")
    with open(tmp_path / "body.obj", "a") as fh:
        fh.write("# changed\n")
    assert runner.render_key(job.tasks["mesh"], "m") != key  # the mesh file's content is in the key
