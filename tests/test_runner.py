"""The job runner on real mocap (import tasks) with the real renderer: outputs, the content-addressed
cache, recovery from interrupted and corrupted runs, the output lock, shards + merge, failures,
and model-task plumbing (dependencies, checkpoint ids in keys) with a labelled test executor."""

from __future__ import annotations

import fcntl
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from flowcore.base.errors import InputError
from flowcore.batch.execution import Executor, TaskRequest
from flowcore.batch.layout import Layout
from flowcore.batch.planning import code_versions, parse_shard, sha256_file, shard_assignment
from flowcore.batch.rendering import render_task
from flowcore.batch.runner import Runner, default_executor

pytestmark = [pytest.mark.data, pytest.mark.gl]
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module", autouse=True)
def _needs_gl():
    from renderer.backend import available_platforms

    if not available_platforms():
        pytest.skip("no off-screen OpenGL (EGL/OSMesa): install libegl1 libegl-mesa0 libgl1-mesa-dri or libosmesa6")

WALK = "${data_root}/bandai2/data/dataset-2_walk_normal_001.bvh.gz"
RUN = "${data_root}/mixamo/Kaya/Running.bvh.gz"


def job_text(extra: str = "", walk_seconds: float = 1.0, width: int = 96) -> str:
    return f"""
name: rt
defaults:
  render: {{width: {width}, height: 96, filmstrip: 0, shadows: false}}
tasks:
  - {{id: walk, kind: import, source: "{WALK}", prompt: a person walks, seconds: {walk_seconds}}}
  - {{id: run, kind: import, source: "{RUN}", prompt: a person runs, seconds: 1, method: mixamo}}
{extra}
comparisons:
  - id: both
    columns: [walk, run]
    rows:
      - [walk, run]
"""


def make(tmp: Path, data_root: Path, text: str):
    (tmp / "rt.yaml").write_text(text)
    from flowcore.batch.jobs import load_job

    return load_job(tmp / "rt.yaml", data_root=data_root)


def run(job, out: Path, executor=None, **kw):
    return Runner(job, out, executor or default_executor(), progress=False, **kw).run()


def video_frames(path: Path) -> int:
    import imageio_ffmpeg

    n, _ = imageio_ffmpeg.count_frames_and_secs(str(path))
    return n


def mtimes(lay: Layout, tid: str) -> dict[str, int]:
    d = lay.task_dir(tid)
    return {p.name: p.stat().st_mtime_ns for p in d.iterdir() if not p.name.startswith(".")}


def test_run_writes_outputs_and_reruns_from_cache(tmp_path, data_root):
    job = make(tmp_path, data_root, job_text())
    out = tmp_path / "out"
    res = run(job, out)
    assert res.ok and {r.status for r in res.records.values()} == {"done"}
    lay = Layout(out / "rt")
    for tid in ("walk", "run"):
        for name in ("motion.npz", "motion.bvh", "video.mp4", "poster.png", "metrics.json", "task.json"):
            assert (lay.task_dir(tid) / name).is_file(), (tid, name)
        assert video_frames(lay.video(tid)) == 30  # 1 s at the default 30 fps (Mixamo is 60 fps)
        meta = json.loads(lay.task_json(tid).read_text())
        assert meta["files"]["video.mp4"] == sha256_file(lay.video(tid))
    with np.load(lay.motion_npz("walk"), allow_pickle=False) as z:
        assert z["positions"].shape[0] == 30 and z["positions"].shape[1] == 22
    m = json.loads(lay.metrics("run").read_text())
    assert m["frames"] == 60 and m["root speed (cm/s)"] > 50  # 60 fps source; clearly moving
    manifest = json.loads(lay.run_json.read_text())
    assert manifest["tasks"]["walk"]["status"] == "done" and manifest["resolved_job"]["name"] == "rt"
    assert manifest["tasks"]["walk"]["backend"] in ("gl", "raster")  # which renderer drew the video
    assert set(manifest["code"]) == set(code_versions()) and len(manifest["code"]["model_code"]) == 16
    page = (lay.root / "compare" / "both.html").read_text()
    assert "../tasks/walk/video.mp4" in page and "plots/both-r0-" in page
    assert res.index == lay.index and "compare/both.html" in lay.index.read_text()
    # the index's footer names the backend that drew each clip (issue 26)
    index = lay.index.read_text()
    backend = manifest["tasks"]["walk"]["backend"]
    footer = index[index.index('<footer class="backends">'):]
    assert f"<strong>{backend}</strong> (2: walk, run)" in footer.replace("run, walk", "walk, run")

    before = {t: mtimes(lay, t) for t in ("walk", "run")}
    res2 = run(job, out)
    assert {r.status for r in res2.records.values()} == {"cached"}
    again = json.loads(lay.run_json.read_text())
    assert again["tasks"]["walk"]["backend"] == manifest["tasks"]["walk"]["backend"]
    assert {t: {k: v for k, v in mtimes(lay, t).items() if k != "task.json"} for t in before} == \
           {t: {k: v for k, v in before[t].items() if k != "task.json"} for t in before}


def test_changes_redo_only_what_they_affect(tmp_path, data_root):
    out = tmp_path / "out"
    job = make(tmp_path, data_root, job_text())
    run(job, out)
    lay = Layout(out / "rt")
    t0 = {t: mtimes(lay, t) for t in ("walk", "run")}

    # 1. a corrupted video is re-rendered; its motion is reused
    lay.video("run").write_bytes(b"not a video")
    res = run(job, out)
    assert res.records["run"].status == "done" and res.records["walk"].status == "cached"
    t1 = mtimes(lay, "run")
    assert t1["motion.npz"] == t0["run"]["motion.npz"] and t1["video.mp4"] != t0["run"]["video.mp4"]
    assert video_frames(lay.video("run")) == 30

    # 2. a render setting of one task: only its video changes
    job = make(tmp_path, data_root, job_text().replace(
        'prompt: a person runs, seconds: 1,', 'prompt: a person runs, seconds: 1, render: {width: 64},'))
    res = run(job, out)
    assert res.records["run"].status == "done" and res.records["walk"].status == "cached"
    assert mtimes(lay, "run")["motion.npz"] == t0["run"]["motion.npz"]

    # 3. a motion parameter (the crop): motion and video are redone
    job = make(tmp_path, data_root, job_text(walk_seconds=0.5).replace(
        'prompt: a person runs, seconds: 1,', 'prompt: a person runs, seconds: 1, render: {width: 64},'))
    res = run(job, out)
    assert res.records["walk"].status == "done" and res.records["run"].status == "cached"
    assert mtimes(lay, "walk")["motion.npz"] != t0["walk"]["motion.npz"]
    assert video_frames(lay.video("walk")) == 15

    # 4. --force
    res = run(job, out, force=["run"])
    assert res.records["run"].status == "done" and res.records["walk"].status == "cached"


def test_interrupted_run_resumes_and_never_trusts_half_written_files(tmp_path, data_root):
    extra = "\n".join(f'  - {{id: w{k}, kind: import, source: "{WALK}", start: {k}, seconds: 1}}' for k in range(4))
    (tmp_path / "rt.yaml").write_text(job_text(extra))
    out = tmp_path / "out"
    env = dict(os.environ, FLOWREEL_DATA_ROOT=str(data_root))
    cmd = [sys.executable, "-m", "flowcore", "run", str(tmp_path / "rt.yaml"), "--out-root", str(out), "--no-pages"]
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    lay = Layout(out / "rt")

    def state(tid):  # None: nothing trusted; "motion": motion finished; "all": motion and video
        try:
            d = json.loads(lay.task_json(tid).read_text())
        except (OSError, ValueError):
            return None
        return "all" if d.get("render_key") else "motion"

    end = time.monotonic() + 120
    while time.monotonic() < end and state("run") != "all":
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)  # kill -9 in the middle of the job
    proc.wait()
    ids = ("walk", "run", "w0", "w1", "w2", "w3")
    before = {t: state(t) for t in ids}
    assert before["walk"] == before["run"] == "all"
    motion_mtime = {t: lay.motion_npz(t).stat().st_mtime_ns for t in ids if before[t]}
    # Simulate the worst moment for one task: files present but its manifest not yet written.
    if before["w3"]:
        lay.task_json("w3").unlink()
        before["w3"] = None
        motion_mtime.pop("w3")
    lay.task_dir("w3").mkdir(parents=True, exist_ok=True)
    lay.video("w3").write_bytes(b"half a video")
    # ... and the temporaries a kill -9 leaves mid-write (atomic_write's and the encoder's names),
    # beside a user's own dot-file that must survive.
    (lay.task_dir("w3") / ".motion.npz.k2j4x9q_.tmp").write_bytes(b"half a motion")
    (lay.task_dir("w3") / ".video.a1b2c3d4.tmp.mp4").write_bytes(b"half a video")
    (lay.root / ".index.html.zz99yy88.tmp").write_text("<html")
    (lay.root / ".keep.tmp").write_text("not ours")
    job = make(tmp_path, data_root, job_text(extra))
    res = run(job, out)
    assert res.ok
    for tid, rec in res.records.items():
        assert rec.status == ("cached" if before[tid] == "all" else "done"), (tid, rec.status, before)
        if before[tid] == "motion":  # finished motions are reused, only the video is redone
            assert lay.motion_npz(tid).stat().st_mtime_ns == motion_mtime[tid]
        assert video_frames(lay.video(tid)) == 30
    leftovers = [p for p in lay.root.rglob(".*") if ".tmp" in p.name and p.name != ".keep.tmp"]
    assert leftovers == []
    assert (lay.root / ".keep.tmp").read_text() == "not ours"


def test_lock_stops_a_second_run(tmp_path, data_root):
    job = make(tmp_path, data_root, job_text())
    lay = Layout(tmp_path / "out" / "rt")
    lay.root.mkdir(parents=True)
    fd = os.open(lay.lock, os.O_RDWR | os.O_CREAT)
    os.write(fd, b"pid 12345 on elsewhere")
    fcntl.flock(fd, fcntl.LOCK_EX)
    try:
        with pytest.raises(InputError, match=r"another flowreel run is writing .*pid 12345"):
            run(job, tmp_path / "out")
        with pytest.raises(InputError, match="another flowreel run"):
            run(job, tmp_path / "out", shard=(1, 2))
    finally:
        os.close(fd)
    assert run(job, tmp_path / "out").ok  # released: runs


def test_shards_split_components_and_merge_builds_pages(tmp_path, data_root):
    assert parse_shard("2/3") == (2, 3)
    for bad in ("0/2", "3/2", "x", "1/0"):
        with pytest.raises(InputError):
            parse_shard(bad)
    text = job_text("  - {id: walk-tall, kind: retarget, source: walk, target_skeleton: tall}")
    job = make(tmp_path, data_root, text)
    a = shard_assignment(job, 2)
    assert a["walk"] == a["walk-tall"] != a["run"]  # a task stays with its source
    assert a == shard_assignment(job, 2)
    assert set(shard_assignment(job, 5).values()) <= {1, 2, 3, 4, 5}
    # without the model, run two import-only shards and merge them
    job = make(tmp_path, data_root, job_text())
    out = tmp_path / "out"
    r1 = run(job, out, shard=(1, 2))
    r2 = run(job, out, shard=(2, 2))
    done1 = {t for t, r in r1.records.items() if r.status == "done"}
    done2 = {t for t, r in r2.records.items() if r.status == "done"}
    assert done1 and done2 and not done1 & done2 and done1 | done2 == {"walk", "run"}
    lay = Layout(out / "rt")
    assert lay.shard_json(1, 2).is_file() and lay.shard_json(2, 2).is_file() and not lay.index.exists()
    merged = Runner(job, out, None, merge=True, progress=False).run()
    assert merged.ok and {r.status for r in merged.records.values()} == {"cached"}
    assert lay.index.is_file() and (lay.root / "compare" / "both.html").is_file()
    assert json.loads(lay.run_json.read_text())["merge"] is True


def test_failures_are_recorded_and_dependents_blocked(tmp_path, data_root):
    extra = ('  - {id: late, kind: import, source: "' + WALK + '", start: 999, seconds: 1}\n'
             "  - {id: late-tall, kind: retarget, source: late, target_skeleton: tall}")
    job = make(tmp_path, data_root, job_text(extra))
    res = run(job, tmp_path / "out")
    assert not res.ok
    assert res.records["late"].status == "failed" and "past the end" in res.records["late"].error
    assert res.records["late-tall"].status == "blocked"
    assert res.records["walk"].status == "done"
    lay = Layout(tmp_path / "out" / "rt")
    assert "past the end" in lay.error_txt("late").read_text()
    assert not lay.task_json("late").exists()
    assert "failed: model: " in lay.index.read_text()


# A test double for the model tasks of flowcore.batch.execution.api_executor: the runner's plumbing, not the model, is under test here.
def _shift_edit(req: TaskRequest):
    from flowcore.motion.motion import Motion

    src = req.source
    root = src.root_pos.copy()
    root[:, 0] += 50.0 * req.task.params["tau_min"]
    return Motion(src.skeleton, src.local_rot, root, src.fps, {"test_double": True})


def test_model_tasks_get_their_source_and_checkpoint_enters_the_key(tmp_path, data_root):
    extra = "  - {id: shifted, kind: edit, source: walk, prompt: p, tau_min: 0.2}"
    job = make(tmp_path, data_root, job_text(extra))
    ex = Executor(model={"edit": _shift_edit}, checkpoint_id=lambda m: "ckpt-A", render=render_task)
    out = tmp_path / "out"
    res = run(job, out, ex)
    assert res.ok
    lay = Layout(out / "rt")
    with np.load(lay.motion_npz("walk")) as a, np.load(lay.motion_npz("shifted")) as b:
        np.testing.assert_allclose(b["root_pos"][:, 0] - a["root_pos"][:, 0], 10.0, atol=1e-6)
        assert json.loads(str(b["meta"]))["params"]["tau_min"] == 0.2
    res = run(job, out, Executor(model={"edit": _shift_edit}, checkpoint_id=lambda m: "ckpt-B", render=render_task))
    assert res.records["shifted"].status == "done" and res.records["walk"].status == "cached"
    none = Executor(model={}, checkpoint_id=lambda m: "ckpt-B", render=render_task)
    res = run(job, out, none, force=["shifted"])
    assert res.records["shifted"].status == "failed" and "no model function" in res.records["shifted"].error


def test_study_is_built_once_per_input_change(tmp_path, data_root):
    extra = ('  - {id: walk2, kind: import, source: "' + WALK + '", start: 2, seconds: 1, method: other}\n'
             "study:\n  sets: 2\n  items:\n    - {a: walk, b: walk2}\n    - {a: run, b: walk2}")
    text = job_text(extra).replace("comparisons:", "x_comparisons:").split("x_comparisons:")[0]
    text = text.replace("method: mixamo", "method: reference")
    job = make(tmp_path, data_root, text)
    res = run(job, tmp_path / "out")
    assert res.ok
    lay = Layout(tmp_path / "out" / "rt")
    part = lay.study_dir("study") / "participant"
    assert (part / "set-1.html").is_file() and (lay.study_dir("study") / "private" / "key.json").is_file()
    stamp = (part / "index.html").stat().st_mtime_ns
    run(job, tmp_path / "out")
    assert (part / "index.html").stat().st_mtime_ns == stamp  # unchanged: not rebuilt
    assert "study/study/participant/index.html" in lay.index.read_text()
    # `flowreel study build` re-packages from the run's videos
    import shutil

    from flowcore.cli.main import main

    shutil.rmtree(part)
    assert main(["study", "build", str(tmp_path / "rt.yaml"), "--out-root", str(tmp_path / "out"),
                 "--data-root", str(data_root)]) == 0
    assert (part / "set-2.html").is_file()


def test_cli_run_prints_the_index_path(tmp_path, data_root, capsys):
    from flowcore.cli.main import main

    (tmp_path / "rt.yaml").write_text(job_text())
    rc = main(["run", str(tmp_path / "rt.yaml"), "--out-root", str(tmp_path / "out"),
               "--data-root", str(data_root)])
    assert rc == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[-1] == str(tmp_path / "out" / "rt" / "index.html")
    assert lines[0] == "tasks: 2 done"


def test_render_pool_with_two_workers(tmp_path, data_root):
    job = make(tmp_path, data_root, job_text())
    res = run(job, tmp_path / "out", jobs=2)
    assert res.ok and {r.status for r in res.records.values()} == {"done"}
    lay = Layout(tmp_path / "out" / "rt")
    for tid in ("walk", "run"):
        assert video_frames(lay.video(tid)) == 30
        assert json.loads(lay.task_json(tid).read_text())["render_key"] == res.records[tid].render_key


def test_remove_stale_temps_takes_only_a_crashed_writers_files(tmp_path):
    """A writer killed mid-write (os._exit inside atomic_write: no cleanup runs) leaves its
    temporary; remove_stale_temps deletes it and nothing else."""
    from flowcore.base.atomic import remove_stale_temps

    (tmp_path / "sub").mkdir()
    code = ("import os, sys; from flowcore.base.atomic import atomic_write; "
            "atomic_write(sys.argv[1], lambda fh: (fh.write(b'half'), fh.flush(), os._exit(3)))")
    rc = subprocess.run([sys.executable, "-c", code, str(tmp_path / "sub" / "motion.npz")], cwd=REPO).returncode
    assert rc == 3
    left = [p.name for p in (tmp_path / "sub").iterdir()]
    assert len(left) == 1 and left[0].startswith(".motion.npz.") and left[0].endswith(".tmp")
    keep = [tmp_path / "motion.npz", tmp_path / ".hidden", tmp_path / ".notes.tmp", tmp_path / "a.tmp"]
    for p in keep:
        p.write_text("user file")
    removed = remove_stale_temps(tmp_path)
    assert [p.name for p in removed] == left
    assert list((tmp_path / "sub").iterdir()) == []
    assert all(p.read_text() == "user file" for p in keep)
