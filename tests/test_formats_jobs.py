"""Job `import` tasks read every registered format (issue 22): the keys format / fps / up / scale /
body_model / mean / std / member, a HumanML3D .npy or an MDM member as an edit / retarget `source`,
and job-file validation lines naming the key. Clips in the published layouts (tests/test_formats.py)."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from flowcore.base.errors import InputWarning, JobError
from flowcore.batch.jobs import load_job
from flowcore.cli.main import main
from flowcore.motion.formats import hml_math as H
from flowcore.motion.formats.positions import smpl22_joints_m
from flowcore.motion.motion import Motion
from test_formats import FIT_TOL_MM, RT_TOL_M, mdm_results, processed, smpl_clip


@pytest.fixture(scope="module")
def job_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fmtjob")
    j = processed(smpl_clip(60, seed=21))
    np.save(tmp / "012314.npy", j.astype(np.float32))
    feats = H.features_from_joints(j)
    mean, std = feats.mean(0), feats.std(0) + 0.1
    np.save(tmp / "mean.npy", mean)
    np.save(tmp / "std.npy", std)
    np.save(tmp / "feats.npy", ((feats - mean) / std).astype(np.float32))
    np.save(tmp / "raw263.npy", feats.astype(np.float32))
    d = mdm_results(tmp / "results.npy", num_samples=2, num_repetitions=1, tmax=50)
    (tmp / "j.yaml").write_text("""name: fmt
defaults:
  render: {video: false}
tasks:
  - {id: joints, kind: import, source: 012314.npy, prompt: a person walks}
  - {id: feats, kind: import, source: feats.npy, format: humanml3d-263, mean: mean.npy, std: std.npy}
  - {id: raw263, kind: import, source: raw263.npy, fps: 30}
  - {id: mdm1, kind: import, source: results.npy, member: 1}
  - {id: copy, kind: retarget, source: joints, target_skeleton: tall, method: copy}
  - {id: fromfile, kind: retarget, source: 012314.npy, target_skeleton: short, method: copy}
""")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", InputWarning)
        rc = main(["run", str(tmp / "j.yaml"), "--out-root", str(tmp / "out")])
    return tmp, rc, j, d


def task_motion(tmp, tid: str) -> Motion:
    return Motion.load(tmp / "out" / "fmt" / "tasks" / tid / "motion.npz")


def test_flowreel_run_imports_humanml3d_and_263_files(job_run):
    tmp, rc, j, _ = job_run
    assert rc == 0
    m = task_motion(tmp, "joints")
    assert (m.n_frames, m.fps) == (60, 20.0) and m.meta["format"] == "humanml3d"
    assert m.meta["fit_error_mm"]["mean_mm"] < FIT_TOL_MM  # the fit's error travels with the motion
    met = json.loads((tmp / "out" / "fmt" / "tasks" / "joints" / "metrics.json").read_text())
    run = json.loads((tmp / "out" / "fmt" / "run.json").read_text())
    assert met["fit error mean (mm)"] == pytest.approx(m.meta["fit_error_mm"]["mean_mm"])
    assert run["tasks"]["joints"]["fit_error_mm"]["max_mm"] == pytest.approx(met["fit error max (mm)"])
    # motion.npz is float32: 1.5 m coordinates round by 1.5 * 2^-24 m
    assert np.abs(smpl22_joints_m(m) - j).max() < FIT_TOL_MM / 1000 + 1e-6
    f = task_motion(tmp, "feats")
    assert (f.n_frames, f.fps) == (60, 20.0) and f.meta["format"] == "humanml3d-263"
    assert f.meta["assumed"]["normalised"] is True
    assert np.abs(smpl22_joints_m(f) - j).max() < RT_TOL_M
    r = task_motion(tmp, "raw263")
    assert (r.n_frames, r.fps) == (60, 30.0) and r.meta["assumed"]["fps"] == 30.0  # fps: the file's rate
    assert (tmp / "out" / "fmt" / "tasks" / "joints" / "motion.bvh").is_file()


def test_mdm_member_and_npy_sources_of_retarget_tasks(job_run):
    tmp, rc, _, d = job_run
    assert rc == 0
    m = task_motion(tmp, "mdm1")
    assert m.n_frames == int(d["lengths"][1]) and m.meta["member"] == "sample01_rep00"
    assert m.meta["prompt"] == d["text"][1]
    for tid in ("copy", "fromfile"):  # a task source and a .npy file source: T frames in and out
        out = task_motion(tmp, tid)
        assert (out.n_frames, out.fps) == (60, 20.0), tid
    run = json.loads((tmp / "out" / "fmt" / "run.json").read_text())
    assert {tid: t["status"] for tid, t in run["tasks"].items()} == dict.fromkeys(
        ("joints", "feats", "raw263", "mdm1", "copy", "fromfile"), "done")


def test_second_run_is_cached(job_run, capsys):
    tmp, _, _, _ = job_run
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", InputWarning)
        assert main(["run", str(tmp / "j.yaml"), "--out-root", str(tmp / "out")]) == 0
    run = json.loads((tmp / "out" / "fmt" / "run.json").read_text())
    assert {t["status"] for t in run["tasks"].values()} == {"cached"}


@pytest.mark.parametrize("task,at,msg", [  # `at`: the text the error's line:column points at
    ("{id: a, kind: import, source: c.npy, formt: humanml3d}", "formt", r"tasks\[0\].formt: unknown key 'formt'"),
    ("{id: a, kind: import, source: c.npy, format: humanml3d-26}", "humanml3d-26",
     r"format: unknown motion format 'humanml3d-26'; expected auto or one of .*humanml3d-263"),
    ("{id: a, kind: import, source: c.npy, fps: 0}", "0}",
     r"tasks\[0\].fps: Input should be greater than or equal to 1"),
    ("{id: a, kind: import, source: c.npy, scale: -1}", "-1", r"tasks\[0\].scale: Input should be greater than 0"),
    ("{id: a, kind: import, source: c.npy, mean: m.npy}", "m.npy", r"mean and std go together"),
    ("{id: a, kind: import, source: c.npy, mean: m.npy, std: nothere.npy}", "nothere", r"std: file not found"),
    ("{id: a, kind: import, source: c.npy, body_model: nodir}", "nodir", r"body_model: folder not found"),
    ("{id: a, kind: import, source: c.npy, member: [1]}", "[1]", r"tasks\[0\].member: .*member must be a sample index"),
    ("{id: a, kind: import, source: c.txt}", "c.txt", r"source: expected a .bvh / .bvh.gz / .npz / .npy"),
])
def test_bad_import_keys_give_a_validation_line_naming_the_key(tmp_path, task, at, msg):
    np.save(tmp_path / "c.npy", smpl_clip(10, seed=22))
    np.save(tmp_path / "m.npy", np.zeros(263))
    (tmp_path / "c.txt").write_text("x")
    (tmp_path / "j.yaml").write_text(f"name: bad\ndefaults:\n  render: {{video: false}}\ntasks:\n  - {task}\n")
    with pytest.raises(JobError, match=msg) as ei:
        load_job(tmp_path / "j.yaml")
    e = ei.value
    assert str(e).startswith(str(tmp_path / "j.yaml")) and len(str(e).splitlines()) == 1, e
    assert (e.line, e.column) == (5, 5 + task.index(at)), e


def test_a_bad_file_fails_its_task_naming_the_file(tmp_path):
    from flowcore.batch.runner import Runner

    np.save(tmp_path / "bad.npy", np.zeros((10, 23, 3), np.float32))
    (tmp_path / "j.yaml").write_text("tasks:\n  - {id: a, kind: import, source: bad.npy}\n")
    res = Runner(load_job(tmp_path / "j.yaml"), tmp_path / "out", None, progress=False, pages=False).run()
    rec = res.records["a"]
    assert rec.status == "failed" and f"{tmp_path / 'bad.npy'}: found a .npy array of shape [10, 23, 3]" in rec.error


def test_humanml3d_clip_retargets_onto_a_mixamo_character(tmp_path, data_root):
    """Issue 22's 'done when': a HumanML3D-joints clip (here a real Bandai walk written by the humanml3d
    writer, in HumanML3D's layout) retargets onto a Mixamo character, T frames in and out, feet on the floor."""
    from flowcore.motion.formats import write_motion
    from flowcore.motion.loading import load_motion

    walk = sorted((data_root / "bandai2" / "data").glob("*walk*.bvh.gz"))[0]
    write_motion(load_motion(walk, topology="flowreel22"), tmp_path / "walk.npy")
    T = np.load(tmp_path / "walk.npy").shape[0]
    (tmp_path / "k.yaml").write_text("""name: kaya
defaults:
  render: {video: false}
tasks:
  - {id: hml, kind: import, source: walk.npy, prompt: a person walks}
  - {id: copy, kind: retarget, source: hml, target_skeleton: '${data_root}/mixamo/Kaya', method: copy}
  - {id: flow, kind: retarget, source: walk.npy, target_skeleton: '${data_root}/mixamo/Kaya', steps: 2}
""")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", InputWarning)
        rc = main(["run", str(tmp_path / "k.yaml"), "--out-root", str(tmp_path / "out"), "--data-root",
                   str(data_root)])
    assert rc == 0
    run = json.loads((tmp_path / "out" / "kaya" / "run.json").read_text())
    for tid in ("copy", "flow"):
        m = Motion.load(tmp_path / "out" / "kaya" / "tasks" / tid / "motion.npz")
        assert (m.n_frames, m.fps) == (T, 20.0), tid
        floor = run["tasks"][tid]["floor"]
        assert floor["status"] == "ok", (tid, floor)  # the lowest foot within the floor check's tolerance


def test_an_import_of_a_whole_results_file_expands_into_one_task_per_sample(tmp_path):
    """No `member`: one task per motion of the file (like `samples`), each with the file's own text as
    its prompt unless the task gives one, labelled by the member's name; the run writes every one."""
    d = mdm_results(tmp_path / "results.npy", num_samples=3, num_repetitions=1, tmax=40)
    (tmp_path / "j.yaml").write_text("""name: mdm
defaults: {render: {video: false}}
tasks:
  - {id: mdm, kind: import, source: results.npy}
  - {id: named, kind: import, source: results.npy, prompt: the same words for all}
comparisons:
  - {id: all, rows: [{cells: ["mdm[sample01_rep00]", "named[sample02_rep00]"]}]}
""")
    job = load_job(tmp_path / "j.yaml")
    mdm = [t for t in job.tasks.values() if t.group == "mdm"]
    assert len(mdm) == 3
    assert [t.params["prompt"] for t in mdm] == list(d["text"])
    assert [t.label for t in mdm] == ["sample00_rep00", "sample01_rep00", "sample02_rep00"]
    assert {t.params["prompt"] for t in job.tasks.values() if t.group == "named"} == {"the same words for all"}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", InputWarning)
        assert main(["run", str(tmp_path / "j.yaml"), "--out-root", str(tmp_path / "out")]) == 0
    for k, t in enumerate(mdm):
        m = Motion.load(tmp_path / "out" / "mdm" / "tasks" / t.id / "motion.npz")
        assert m.n_frames == int(d["lengths"][k])  # each sample cropped to its own length
