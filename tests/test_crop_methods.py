"""Source crops (`start` / `seconds`), retarget baselines as methods (`method: copy | copy_ik`,
`--method`), one source of defaults for the CLI and job files, and input checks that run before
any model loads. Real mocap (bandai2 walk); no task here loads the model."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flowcore.model import api

from flowcore.motion import baselines
from flowcore.base import defaults as D
from flowcore.cli.main import build_parser, main
from flowcore.base.errors import InputError, JobError
from flowcore.batch.jobs import Defaults, parse_job
from flowcore.motion.motion import Motion
from flowcore.motion.loading import load_motion

pytestmark = pytest.mark.data
REPO = Path(__file__).resolve().parents[1]
WALK_REL = "bandai2/data/dataset-2_walk_normal_001.bvh.gz"


@pytest.fixture(scope="module")
def walk_path(data_root: Path) -> Path:
    return data_root / WALK_REL


@pytest.fixture(scope="module")
def walk(walk_path: Path) -> Motion:
    return load_motion(walk_path, topology="flowreel22")


@pytest.fixture
def no_model(monkeypatch):
    """Any attempt to load the model fails the test."""

    def boom(*a, **k):
        raise AssertionError("api.Engine.load was called")

    monkeypatch.setattr(api.Engine, "load", classmethod(lambda cls, *a, **k: boom()))


# ------------------------------------------------------------------------------------------------
# Motion.cropped
# ------------------------------------------------------------------------------------------------

def test_cropped_frames_first_pose_and_meta(walk: Motion):
    fps = walk.fps
    c = walk.cropped(1.0, 2.0)
    a = int(round(1.0 * fps))
    assert c.n_frames == int(round(2.0 * fps))
    assert c.fps == fps and c.skeleton is walk.skeleton
    np.testing.assert_array_equal(c.local_rot[0], walk.local_rot[a])
    np.testing.assert_array_equal(c.root_pos, walk.root_pos[a:a + c.n_frames])
    np.testing.assert_array_equal(c.contacts, walk.contacts[a:a + c.n_frames])
    np.testing.assert_allclose(c.positions()[0], walk.positions()[a], atol=1e-9)
    assert c.meta["crop"] == {"start_s": 1.0, "seconds": 2.0, "start_frame": a, "frames": c.n_frames,
                              "source_frames": walk.n_frames}
    to_end = walk.cropped(0.5)
    assert to_end.n_frames == walk.n_frames - int(round(0.5 * fps))
    assert walk.cropped(walk.duration - 0.5, 100.0).n_frames == int(round(0.5 * fps))  # stops at the end


@pytest.mark.parametrize("start, seconds, pattern", [
    (-1.0, None, r"start must be >= 0 seconds, got -1"),
    (0.0, 0.0, r"seconds must be > 0, got 0"),
    (100.0, None, r"start=100 s is past the end of the clip"),
    (1.0, 0.01, r"leaves 0 frame\(s\), need at least 3"),
])
def test_cropped_errors_name_the_value_and_the_clip_length(walk: Motion, start, seconds, pattern):
    with pytest.raises(InputError, match=pattern) as info:
        walk.cropped(start, seconds)
    assert f"{walk.duration:.3f} s long" in str(info.value)


# ------------------------------------------------------------------------------------------------
# Job keys: start / seconds / method
# ------------------------------------------------------------------------------------------------

BAD = [
    # (task line, the bad value as written (the error must point at it), pattern)
    ("  - {id: r, kind: retarget, source: x.bvh, target_skeleton: tall, start: -1}\n", "-1",
     r"tasks\[0\]\.start: Input should be greater than or equal to 0"),
    ("  - {id: r, kind: retarget, source: x.bvh, target_skeleton: tall, seconds: 0}\n", "0}",
     r"tasks\[0\]\.seconds: Input should be greater than 0"),
    ("  - {id: e, kind: edit, source: x.bvh, prompt: p, source_prompt: s, start: soon}\n", "soon",
     r"tasks\[0\]\.start: Input should be a valid number"),
    ("  - {id: r, kind: retarget, source: x.bvh, target_skeleton: tall, method: copyik}\n", "copyik",
     r"tasks\[0\]\.method: Input should be 'flow', 'copy', 'copy_ik', 'copy_floor' or 'rule' \(got 'copyik'\)"),
    ("  - {id: r, kind: edit_retarget, source: x.bvh, prompt: p, target_skeleton: tall, seconds: -2}\n", "-2",
     r"tasks\[0\]\.seconds: Input should be greater than 0"),
]


@pytest.mark.parametrize("task, value, pattern", BAD)
def test_bad_crop_and_method_keys_name_file_line_col(tmp_path: Path, task, value, pattern):
    at = (2, task.index(value) + 1)
    with pytest.raises(JobError, match=pattern) as info:
        parse_job("tasks:\n" + task, tmp_path / "job.yaml")
    e = info.value
    assert (e.line, e.column) == at
    assert str(e).startswith(f"{tmp_path / 'job.yaml'}:{at[0]}:{at[1]}: ")


def _job(tmp_path: Path, data_root: Path, tasks: str):
    text = ("defaults:\n  render: {video: false}\ntasks:\n"
            f'  - {{id: src, kind: import, source: "${{data_root}}/{WALK_REL}", prompt: a person walks, seconds: 3}}\n'
            + tasks)
    (tmp_path / "j.yaml").write_text(text)
    return parse_job(text, tmp_path / "j.yaml", data_root)


def test_crop_and_method_enter_the_spec(tmp_path: Path, data_root: Path):
    job = _job(tmp_path, data_root,
               "  - {id: a, kind: retarget, source: src, target_skeleton: tall}\n"
               "  - {id: b, kind: retarget, source: src, target_skeleton: tall, start: 0.5, seconds: 1}\n"
               "  - {id: c, kind: retarget, source: src, target_skeleton: tall, method: copy}\n"
               "  - {id: s, kind: retarget, source: src, target_skeleton: tall, sweep: {method: [flow, copy_ik]}}\n"
               "  - {id: e, kind: edit, source: src, prompt: x, start: 1}\n")
    t = job.tasks
    assert "start" not in t["a"].params and t["a"].params["method"] == "flow"
    assert (t["b"].params["start"], t["b"].params["seconds"]) == (0.5, 1.0)
    assert t["a"].spec() != t["b"].spec()  # the crop is in the cache key
    assert t["c"].params == {"prompt": "", "method": "copy"} and t["c"].method == "copy"
    assert t["a"].method == "ours" and t["a"].uses_model and not t["c"].uses_model
    assert [t[k].params["method"] for k in ("s__method-flow", "s__method-copy-ik")] == ["flow", "copy_ik"]
    assert t["e"].params["start"] == 1.0


# ------------------------------------------------------------------------------------------------
# Runs without the model
# ------------------------------------------------------------------------------------------------

def test_copy_job_runs_without_loading_the_model(tmp_path: Path, data_root: Path, walk_path: Path, no_model,
                                                 monkeypatch):
    from flowcore.batch import runner
    from flowcore.motion.presets import skeleton_preset
    from flowcore.batch.execution import baseline_target
    from flowcore.batch.runner import Runner, default_executor

    codes = runner.code_versions()  # fixed: others editing flowcore/ mid-test must not void the cache
    monkeypatch.setattr(runner, "code_versions", lambda: codes)

    job = _job(tmp_path, data_root,
               "  - {id: c, kind: retarget, source: src, target_skeleton: tall, method: copy, start: 0.5, seconds: 2}\n"
               "  - {id: k, kind: retarget, source: src, target_skeleton: short, method: copy_ik}\n"
               "  - {id: late, kind: retarget, source: src, target_skeleton: tall, method: copy, start: 5}\n")
    res = Runner(job, tmp_path / "out", default_executor(), pages=False, progress=False).run()
    status = {k: r.status for k, r in res.records.items()}
    assert status == {"src": "done", "c": "done", "k": "done", "late": "failed"}
    assert "start=5 s is past the end of the clip" in res.records["late"].error
    assert "3.000 s long" in res.records["late"].error
    man = json.loads(res.manifest.read_text())
    assert man["checkpoints"] == {}  # no checkpoint was even hashed
    planned = {t["id"]: t for t in man["resolved_job"]["tasks"]}
    assert planned["c"]["method"] == "copy" and planned["c"]["params"]["method"] == "copy"
    out = Motion.load(res.out_dir / "tasks" / "c" / "motion.npz")
    assert out.meta["method"] == "copy" and out.n_frames == 60
    src = load_motion(walk_path, topology="flowreel22").cropped(0, 3).cropped(0.5, 2)
    want = baselines.copy_retarget(src, baseline_target(job.tasks["c"].skeleton, "default"))
    np.testing.assert_allclose(out.positions(), want.positions(), atol=1e-3)
    assert Motion.load(res.out_dir / "tasks" / "k" / "motion.npz").meta["method"] == "copy_ik"
    assert baseline_target(job.tasks["c"].skeleton, "default").name == skeleton_preset("tall").name
    # a changed crop reruns only that task
    job2 = _job(tmp_path, data_root,
                "  - {id: c, kind: retarget, source: src, target_skeleton: tall, method: copy, start: 1, seconds: 2}\n"
                "  - {id: k, kind: retarget, source: src, target_skeleton: short, method: copy_ik}\n")
    res2 = Runner(job2, tmp_path / "out", default_executor(), pages=False, progress=False).run()
    assert {k: r.status for k, r in res2.records.items()} == {"src": "cached", "c": "done", "k": "cached"}


def test_cli_retarget_copy_equals_copy_retarget(tmp_path: Path, walk_path: Path, walk: Motion, no_model, capsys):
    rc = main(["retarget", "--source", str(walk_path), "--target-skeleton", "tall", "--method", "copy",
               "--start", "1", "--seconds", "2", "--out", str(tmp_path / "o")])
    assert rc == 0
    out = Motion.load(tmp_path / "o" / "motion.npz")
    src = walk.cropped(1.0, 2.0)
    want = baselines.copy_retarget(src, api.resolve_skeleton("tall", src.skeleton))
    assert out.n_frames == want.n_frames == 60
    np.testing.assert_allclose(out.positions(), want.positions(), atol=1e-3)
    assert out.meta["method"] == "copy" and out.meta["crop"]["start_frame"] == 30


@pytest.mark.parametrize("argv, pattern", [
    (["--source", "missing.bvh"], r"--source: no such file"),
    (["--start", "100"], r"start=100 s is past the end of the clip: the clip is 9.100 s long"),
    (["--seconds", "0"], r"--seconds must satisfy 0 < --seconds"),
    (["--tau-min", "1"], r"--tau-min must satisfy 0 <= --tau-min < 1, got 1"),
    (["--steps", "0"], r"--steps must satisfy 1 <= --steps"),
    (["--target-skeleton", "talll"], r"unknown skeleton 'talll'"),
])
def test_cli_inputs_are_checked_before_the_model_loads(tmp_path, walk_path, no_model, capsys, argv, pattern):
    base = {"--source": str(walk_path), "--target-skeleton": "tall", "--out": str(tmp_path / "o")}
    base.update(dict(zip(argv[::2], argv[1::2])))
    rc = main(["retarget", *[x for kv in base.items() for x in kv]])
    assert rc == 2
    err = capsys.readouterr().err
    assert re.search(pattern, err), err


def test_cli_edit_crop_is_checked_before_the_model_loads(tmp_path, walk_path, no_model, capsys):
    rc = main(["edit", "--source", str(walk_path), "--source-prompt", "walk", "--prompt", "x",
               "--start", "9.05", "--out", str(tmp_path / "o")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "--start 9.05" in err and "need at least 3" in err and "9.100 s long" in err


# ------------------------------------------------------------------------------------------------
# One source of defaults
# ------------------------------------------------------------------------------------------------

def _parse(*argv: str):
    return build_parser().parse_args(list(argv))


def test_cli_defaults_equal_job_defaults():
    jd = Defaults()
    r = _parse("retarget", "--source", "x", "--target-skeleton", "tall", "--out", "o")
    assert (r.steps, r.seed, r.postprocess) == (jd.retarget.steps, jd.seed, jd.postprocess) == (
        D.RETARGET.steps, D.RETARGET.seed, D.RETARGET.postprocess)
    assert (r.tau_min, r.w_skel) == (jd.retarget.tau_min, jd.retarget.w_skel)
    assert (r.n_avg, r.tail_steps, r.variant, r.method) == (D.RETARGET.n_avg, D.RETARGET.tail_steps,
                                                            D.RETARGET.variant, D.RETARGET.method)
    assert r.postprocess is True
    assert _parse("retarget", "--source", "x", "--target-skeleton", "t", "--out", "o",
                  "--no-postprocess").postprocess is False
    e = _parse("edit", "--source", "x", "--prompt", "p", "--out", "o")
    assert (e.steps, e.postprocess, e.tau_min, e.w_src_text, e.w_tgt_text, e.n_avg) == (
        jd.edit.steps, jd.postprocess, jd.edit.tau_min, jd.edit.w_src, jd.edit.w_tgt, jd.edit.n_avg)
    g = _parse("generate", "--prompt", "p", "--out", "o")
    assert (g.steps, g.solver, g.postprocess, g.w_text, g.w_skel, g.heading) == (
        jd.generate.steps, jd.generate.solver, jd.postprocess, jd.generate.w_text, jd.generate.w_skel,
        jd.generate.heading) == (D.GENERATE.steps, D.GENERATE.solver, D.GENERATE.postprocess, D.GENERATE.w_text,
                                 D.GENERATE.w_skel, D.GENERATE.heading)


def test_retarget_help_shows_defaults_and_imports_no_torch():
    proc = subprocess.run([sys.executable, "-X", "importtime", "-m", "flowcore", "retarget", "--help"],
                          cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0
    assert "torch" not in proc.stderr
    help_text = " ".join(proc.stdout.split())
    assert f"(default {D.RETARGET.steps}" in help_text and "--no-postprocess" in help_text
    assert "{flow,copy,copy_ik,copy_floor,rule}" in help_text and "--no-floor" in help_text
