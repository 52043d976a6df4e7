"""Executors behind one interface (flowcore.batch.executors) without a cluster: the `executor:` block
of a job file, stages and their selection, a member's signals (SIGUSR1: finish the task and stop for
a requeue; SIGKILL mid-task: nothing half-written is taken as done) and the member script run by
bash itself. Real runner, real import tasks on ../shared/data mocap, no model, no video."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from flowcore.base.errors import JobError
from flowcore.batch.executors import RunOptions, get_executor
from flowcore.batch.executors.local import EXIT_REQUEUE
from flowcore.batch.executors.slurm import fuse_stages, member_script, plan_stages, sbatch_resources
from flowcore.batch.jobs import load_job, parse_job
from flowcore.batch.layout import Layout
from flowcore.batch.runner import Runner, default_executor, parse_stage, run_job, task_depths

pytestmark = pytest.mark.data
REPO = Path(__file__).resolve().parents[1]
WALK = "${data_root}/bandai2/data/dataset-2_walk_normal_001.bvh.gz"


def chain_job(n: int = 4, seconds: float = 0.5, extra: str = "") -> str:
    """n imports (depth 0) and n copy retargets of them (depth 1): no model, no video."""
    starts = ", ".join(str(round(k * (8.5 - seconds) / n, 2)) for k in range(n))  # the clip is 9.1 s
    return f"""
name: ex
defaults: {{render: {{video: false}}}}
tasks:
  - {{id: w, kind: import, source: "{WALK}", prompt: walk, seconds: {seconds}, sweep: {{start: [{starts}]}}}}
  - {{id: c, kind: retarget, source: w, target_skeleton: tall, method: copy}}
{extra}"""


def write(tmp: Path, text: str, name: str = "ex.yaml") -> Path:
    (tmp / name).write_text(text)
    return tmp / name


# ---- the executor block --------------------------------------------------------------------------

def test_executor_block_is_validated_with_its_line(tmp_path, data_root):
    text = chain_job() + "executor: {kind: slurm, members: 3, time: 'soon', stages: {render: {gpus: 1}}}\n"
    with pytest.raises(JobError) as e:
        parse_job(text, tmp_path / "j.yaml", data_root)
    assert "executor.time" in str(e.value) and "Slurm time" in str(e.value) and "j.yaml:" in str(e.value)
    with pytest.raises(JobError) as e:
        parse_job(text.replace("'soon'", "'1:00:00'").replace("render:", "paint:"), tmp_path / "j.yaml",
                  data_root)
    assert "paint" in str(e.value)
    job = parse_job(text.replace("'soon'", "'1:00:00'") + "", tmp_path / "j.yaml", data_root)
    b = job.executor
    assert (b.kind, b.members, b.retries) == ("slurm", 3, 1)
    assert sbatch_resources(b.resources("render")) == ["--time=1:00:00", "--gres=gpu:1"]
    assert sbatch_resources(b.resources("model")) == ["--time=1:00:00"]
    assert "gpus" not in job.executor.model_copy(update={"gpus": 2}).resources("pages")  # pages: never a GPU


def test_stages_follow_dependency_depth(tmp_path, data_root):
    job = parse_job(chain_job(2) + "  - {id: v, kind: import, source: \"" + WALK + "\", seconds: 0.5, "
                    "render: {video: true}}\n", tmp_path / "j.yaml", data_root)
    depth = task_depths(job)
    assert depth[job.groups["w"][0]] == 0 and depth[job.groups["c"][1]] == 1 and depth["v"] == 0
    runner = Runner(job, tmp_path / "out", default_executor())
    recs = runner.survey()
    assert {r.status for r in recs.values()} == {"missing", "blocked"}
    stages = plan_stages(job, runner.selected, recs, depth)
    assert stages == ["model:0", "model:1", "render"]
    assert parse_stage("model:1") == ({1}, False) and parse_stage("render") == (set(), True)
    assert parse_stage("model:0+model:1+render") == ({0, 1}, True) and parse_stage(None) == (None, True)
    for bad in ("paint", "model:0+paint", "model:"):
        with pytest.raises(Exception, match="model:K or render"):
            parse_stage(bad)
    # one array for stages that ask for the same resources; a GPU for rendering only splits it there
    same = parse_job(chain_job(1, extra="executor: {kind: slurm, cpus: 2}\n"), tmp_path / "s.yaml", data_root)
    assert fuse_stages(stages, same.executor.resources) == ["model:0+model:1+render"]
    gpu = parse_job(chain_job(1, extra="executor: {kind: slurm, stages: {render: {gpus: 1}}}\n"),
                    tmp_path / "g.yaml", data_root)
    assert fuse_stages(stages, gpu.executor.resources) == ["model:0+model:1", "render"]


def test_model_stages_then_render_stage_give_the_local_result(tmp_path, data_root):
    # a job file that asks for Slurm: its members' stages and slices run here, locally
    job = load_job(write(tmp_path, chain_job(2, extra="executor: {kind: slurm, members: 2}\n")), data_root)
    ref = run_job(job, tmp_path / "ref", RunOptions(executor="local", pages=False))
    assert ref.code == 0
    for stage in ("model:0", "model:1", "render"):
        res = run_job(job, tmp_path / "st", RunOptions(stage=stage, shard=(1, 1), pages=False))
        assert res.code == 0, res.lines
    for k in (1, 2):  # the stages fused, as a member of a one-array submission runs them
        res = run_job(job, tmp_path / "fused", RunOptions(stage="model:0+model:1+render", shard=(k, 2), pages=False))
        assert res.code == 0, res.lines
    a = Layout(job.output_dir(tmp_path / "ref"))
    for b in (Layout(job.output_dir(tmp_path / "st")), Layout(job.output_dir(tmp_path / "fused"))):
        for tid in job.tasks:
            assert a.motion_npz(tid).read_bytes() == b.motion_npz(tid).read_bytes()
            assert a.motion_bvh(tid).read_bytes() == b.motion_bvh(tid).read_bytes()
            assert b.task_json(tid).is_file()


def test_members_render_their_slices_comparison_rows_and_the_merge_reuses_them(tmp_path, data_root):
    """A row of one source and what was made from it is one member's work; a row across slices is the
    merge's. Whoever makes them, the row renders are the local run's, byte for byte."""
    text = ("name: rows\ndefaults: {render: {video: true, width: 48, height: 48, filmstrip: 0, shadows: false}}\n"
            f'tasks:\n  - {{id: v, kind: import, source: "{WALK}", prompt: walk, seconds: 0.5, sweep: {{start: [0, 4]}}}}\n'
            "  - {id: cv, kind: retarget, source: v, target_skeleton: short, method: copy}\n"
            "comparisons:\n  - {id: cmp, rows: [['v[start 0]', 'cv[start 0]'], ['v[start 4]', 'cv[start 4]'], [v]]}\n")
    job = load_job(write(tmp_path, text), data_root)
    assert run_job(job, tmp_path / "ref", RunOptions(executor="local")).code == 0
    ref = Layout(job.output_dir(tmp_path / "ref")).compare_dir("cmp")
    want = {p.name: p.read_bytes() for p in ref.iterdir()}
    assert {n.split("-")[0] for n in want} == {"r0", "r1", "r2"}
    for k in (1, 2):
        assert run_job(job, tmp_path / "o", RunOptions(stage="model:0+model:1+render", shard=(k, 2),
                                                       pages=False)).code == 0
    d = Layout(job.output_dir(tmp_path / "o")).compare_dir("cmp")
    made = {p.name: p.stat().st_mtime_ns for p in d.iterdir()}
    assert {n.split("-")[0] for n in made} == {"r0", "r1"}  # row 2 spans both slices: the merge's
    assert run_job(job, tmp_path / "o", RunOptions(merge=True)).code == 0
    assert {p.name: p.read_bytes() for p in d.iterdir()} == want
    assert all((d / n).stat().st_mtime_ns == m for n, m in made.items())  # found, not rendered again


def test_a_stage_does_not_redo_a_failed_earlier_stage(tmp_path, data_root):
    (tmp_path / "bad.bvh").write_text("HIERARCHY\nROOT nonsense\n")
    job = load_job(write(tmp_path, chain_job(1) + "  - {id: bad, kind: import, source: bad.bvh, prompt: x}\n"
                         "  - {id: bad2, kind: retarget, source: bad, target_skeleton: tall, method: copy}\n"),
                   data_root)
    assert run_job(job, tmp_path / "o", RunOptions(stage="model:0", shard=(1, 1), pages=False)).code == 0
    lay = Layout(job.output_dir(tmp_path / "o"))
    assert lay.error_txt("bad").is_file() and not lay.task_json("bad").exists()
    before = lay.error_txt("bad").stat().st_mtime_ns
    res = run_job(job, tmp_path / "o", RunOptions(stage="model:1", shard=(1, 1), pages=False))
    assert res.code == 0 and res.summary["failed"]["bad"].startswith("model:")
    assert lay.error_txt("bad").stat().st_mtime_ns == before  # not tried again by the later stage
    assert lay.task_json("c").is_file() and not lay.task_json("bad2").exists()


# ---- a member's signals ---------------------------------------------------------------------------

def member(job: Path, out: Path, data_root: Path, stage: str = "model:0") -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "flowcore.cli.main", "run", str(job), "--out-root", str(out),
                             "--data-root", str(data_root), "--shard", "1/1", "--stage", stage, "--no-pages",
                             "--jobs", "1"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})


def wait_for(pred, timeout: float = 120.0) -> None:
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout:
            raise AssertionError("timed out")
        time.sleep(0.05)


def test_sigusr1_finishes_the_task_and_stops_for_a_requeue(tmp_path, data_root):
    jf = write(tmp_path, chain_job(6, seconds=1.5))
    job = load_job(jf, data_root)
    lay = Layout(job.output_dir(tmp_path / "o"))
    p = member(jf, tmp_path / "o", data_root)
    ws = job.groups["w"]
    wait_for(lambda: lay.task_json(ws[0]).is_file() or p.poll() is not None)
    p.send_signal(signal.SIGUSR1)
    out, err = p.communicate(timeout=120)
    assert p.returncode == EXIT_REQUEUE, err
    assert "SIGUSR1: finishing the current task" in err
    made = [t for t in job.tasks if lay.task_json(t).is_file()]
    assert 1 <= len(made) < 6  # stopped between tasks, with what it finished recorded
    recs = Runner(job, tmp_path / "o", default_executor()).survey()
    assert all(recs[t].status == "cached" for t in made)
    # the requeued member goes on from there
    p = member(jf, tmp_path / "o", data_root)
    out, err = p.communicate(timeout=300)
    assert p.returncode == 0, err
    assert all(lay.task_json(t).is_file() for t in ws)


def test_a_member_killed_mid_task_leaves_nothing_taken_as_done(tmp_path, data_root):
    jf = write(tmp_path, chain_job(6, seconds=1.5))
    job = load_job(jf, data_root)
    lay = Layout(job.output_dir(tmp_path / "o"))
    p = member(jf, tmp_path / "o", data_root)
    # kill it while the second task writes: its folder exists, its task.json does not
    ws = job.groups["w"]
    wait_for(lambda: lay.task_dir(ws[1]).is_dir() or p.poll() is not None)
    p.kill()
    p.communicate(timeout=60)
    recs = Runner(job, tmp_path / "o", default_executor()).survey()
    for tid, r in recs.items():
        assert (r.status == "cached") == lay.task_json(tid).is_file()
    assert recs[ws[1]].status in ("missing", "cached")
    # the rerun redoes what was cut, and its outputs are those of a clean run
    assert run_job(job, tmp_path / "o", RunOptions(stage="model:0", shard=(1, 1), pages=False)).code == 0
    assert run_job(job, tmp_path / "ref", RunOptions(stage="model:0", shard=(1, 1), pages=False)).code == 0
    ref = Layout(job.output_dir(tmp_path / "ref"))
    for tid in ws:
        assert lay.motion_npz(tid).read_bytes() == ref.motion_npz(tid).read_bytes()
    assert not [f for f in lay.root.rglob("*") if ".tmp" in f.name or f.name.startswith(".flowreel-tmp")]


# ---- the member script, run by bash itself -------------------------------------------------------

def test_member_script_records_a_final_failure_and_clears_it_on_success(tmp_path, data_root):
    jf = write(tmp_path, chain_job(1))
    job = load_job(jf, data_root)
    lay = Layout(job.output_dir(tmp_path / "o"))
    (lay.root / "slurm" / "logs").mkdir(parents=True)
    base = [sys.executable, "-m", "flowcore.cli.main", "run", str(jf), "--out-root", str(tmp_path / "o"),
            "--data-root", str(data_root), "--stage", "model:0", "--no-pages"]
    env = {**os.environ, "SLURM_ARRAY_TASK_ID": "0", "SLURM_ARRAY_JOB_ID": "1", "SLURM_RESTART_COUNT": "0"}
    bad = tmp_path / "bad.sh"
    bad.write_text(member_script("model:0", base + ["--threads", "0"], 1, 0, lay))  # refused: exit 2
    res = subprocess.run(["bash", str(bad)], cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode != 0
    (rec,) = [json.loads(f.read_text()) for f in (lay.root / "slurm" / "failed").glob("*.json")]
    assert rec["stage_name"] == "model:0" and rec["index"] == 0 and rec["exit"] == res.returncode
    good = tmp_path / "good.sh"
    good.write_text(member_script("model:0", base, 1, 0, lay))
    res = subprocess.run(["bash", str(good)], cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    assert not list((lay.root / "slurm" / "failed").glob("*.json"))
    assert lay.task_json("w__start-0.0").is_file()


def test_unknown_executor_is_a_clear_error():
    with pytest.raises(Exception, match="expected one of local, slurm"):
        get_executor("cloud")
