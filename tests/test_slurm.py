"""`flowreel run --executor slurm` on a real one-node Slurm (scripts/cluster.sh up; Debian's slurm-wlm
with munge, no accounting): stages as job arrays with aftercorr dependencies and a merge job, outputs
identical to a local run's, a failing task reported by `flowreel status` and run.json while the others
finish, `scancel` of one member then a rerun that redoes only that member, a member SIGKILLed mid-task
leaving nothing half-made taken as done, and SIGUSR1 (what Slurm sends before a time limit) requeueing
a member that then finishes. Tiny jobs: import tasks, copy retargets, one 4-step generation and one
4-step edit, 64x64 videos."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from flowcore.batch.executors.state import ACTIVE, read_submission, slurm_states
from flowcore.batch.jobs import load_job
from flowcore.batch.layout import Layout
from flowcore.batch.runner import Runner, default_executor

pytestmark = [pytest.mark.data, pytest.mark.slow]
REPO = Path(__file__).resolve().parents[1]
WALK = "${data_root}/bandai2/data/dataset-2_walk_normal_001.bvh.gz"


@pytest.fixture(scope="module")
def slurm() -> None:
    why = None
    if shutil.which("sbatch") is None:
        why = "Slurm is not installed (bash scripts/cluster.sh up installs and starts it)"
    else:
        res = subprocess.run(["sinfo", "-h", "-o", "%T"], capture_output=True, text=True, timeout=30)
        states = res.stdout.split()
        if res.returncode != 0 or not any(s.rstrip("*") in ("idle", "mixed", "allocated") for s in states):
            why = f"no Slurm node is up ({(res.stderr or res.stdout).strip() or 'none'}): bash scripts/cluster.sh up"
    if why:
        if os.environ.get("CI") == "true":
            pytest.fail(why)
        pytest.skip(why)


def flowreel(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "flowcore.cli.main", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout, env={**os.environ, "OMP_NUM_THREADS": "1"})


def imports(n: int, seconds: float) -> str:
    starts = ", ".join(str(round(k * (8.5 - seconds) / n, 2)) for k in range(n))  # the clip is 9.1 s
    return (f'  - {{id: w, kind: import, source: "{WALK}", prompt: walk, seconds: {seconds}, '
            f'sweep: {{start: [{starts}]}}}}\n')


def submit_imports(tmp_path: Path, name: str, n: int, seconds: float, executor: str, data_root: Path):
    """A job of `n` imports of the walk with `executor` (the job file's block), submitted without
    waiting and without pages: (job file, job, output root, layout, its one stage's record)."""
    jf = tmp_path / f"{name}.yaml"
    jf.write_text(f"name: {name}\ndefaults: {{render: {{video: false}}}}\ntasks:\n" + imports(n, seconds)
                  + f"executor: {executor}\n")
    job = load_job(jf, data_root)
    out = tmp_path / "o"
    res = flowreel("run", str(jf), "--out-root", str(out), "--data-root", str(data_root), "--no-pages")
    assert res.returncode == 0 and "submitted to Slurm" in res.stdout, res.stderr
    lay = Layout(job.output_dir(out))
    (stage,) = read_submission(lay)["stages"]
    return jf, job, out, lay, stage


def member_pid(job_file: Path, timeout: float = 300) -> int:
    """The pid of the member's `flowreel run JOB_FILE ... --shard` process (this one-node cluster runs
    it on this machine), once it exists."""
    t0 = time.monotonic()
    while True:
        for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
            try:
                args = cmdline.read_bytes().split(b"\0")
            except OSError:   # gone meanwhile
                continue
            if str(job_file).encode() in args and b"--shard" in args and b"run" in args:
                return int(cmdline.parent.name)
        assert time.monotonic() - t0 < timeout, "the member never started"
        time.sleep(0.05)


def wait_gone(ids: list[str], timeout: float = 600) -> None:
    t0 = time.monotonic()
    while any(v["state"] in ACTIVE for v in slurm_states(ids).values()):
        assert time.monotonic() - t0 < timeout, slurm_states(ids)
        time.sleep(1)


def masked_index(path: Path) -> str:
    """index.html without its run record (each task's status, `done` in a run that made it and
    `cached` in a merge that found it made, and its wall time; the counts of those and the time the
    page was updated): the rest must be identical."""
    text = re.sub(r'<td class="status-[^"]*">.*?</td>\s*<td>[^<]*</td>', "<td>(run record)</td>",
                  path.read_text(), flags=re.S)
    return re.sub(r"<tr><th>(tasks|updated)</th><td>[^<]*</td></tr>", r"<tr><th>\1</th><td>(run record)</td></tr>",
                  text)


def test_a_job_through_slurm_matches_a_local_run_and_reports_its_failure(tmp_path, slurm, data_root):
    (tmp_path / "bad.bvh").write_text("HIERARCHY\nROOT broken\n")
    text = ("name: sl\ndefaults: {steps: 4, edit: {tau_min: 0.5},\n"
            "           render: {video: false, width: 64, height: 64, filmstrip: 0, shadows: false}}\n"
            "tasks:\n" + imports(8, 0.5)
            + "  - {id: c, kind: retarget, source: w, target_skeleton: tall, method: copy}\n"
            f'  - {{id: v, kind: import, source: "{WALK}", prompt: walk, seconds: 0.5, render: {{video: true}},'
            " sweep: {start: [0, 4]}}\n"
            "  - {id: cv, kind: retarget, source: v, target_skeleton: short, method: copy, render: {video: true}}\n"
            f'  - {{id: src, kind: import, source: "{WALK}", prompt: a person walks, seconds: 1, method: source,'
            " render: {video: true}}\n"
            "  - {id: gen, kind: generate, prompt: a person walks, seconds: 1, seed: 1, method: regen,"
            " render: {video: true}}\n"
            "  - {id: ed, kind: edit, source: src, prompt: a person walks with a limp, seed: 1, method: ours,"
            " render: {video: true}}\n"
            "  - {id: bad, kind: import, source: bad.bvh, prompt: broken}\n"
            "comparisons:\n  - {id: cmp, columns: [a, b], rows: [['v[start 0]', 'cv[start 0]']]}\n"
            "study: {id: st, sets: 1, seed: 1, items: [{source: src, a: ed, b: gen}]}\n"
            # a time limit of its own for rendering: the model stages are one array, render another after it
            "executor: {kind: slurm, members: 2, max_parallel: 2, retries: 0, cpus: 1, stages: {render: {time: '0:30:00'}}}\n")
    jf = tmp_path / "sl.yaml"
    jf.write_text(text)
    job = load_job(jf, data_root)
    assert len(job.tasks) == 24
    assert {job.tasks[t].kind for t in job.tasks} == {"import", "retarget", "generate", "edit"}
    local = flowreel("run", str(jf), "--out-root", str(tmp_path / "local"), "--data-root", str(data_root),
                     "--executor", "local", "--jobs", "1")
    assert local.returncode == 1 and "bad: failed" in local.stderr  # the one broken task, locally too
    res = flowreel("run", str(jf), "--out-root", str(tmp_path / "sl"), "--data-root", str(data_root), "--wait")
    assert res.returncode == 1, res.stdout + res.stderr
    a, b = Layout(job.output_dir(tmp_path / "local")), Layout(job.output_dir(tmp_path / "sl"))
    sub = read_submission(b)
    assert [s["name"] for s in sub["stages"]] == ["model:0+model:1", "render", "pages"]
    assert sub["indices"] == [0, 1]
    for tid in job.tasks:
        if tid == "bad":
            continue
        for name in ("motion.npz", "motion.bvh") + (("video.mp4", "poster.png") if job.tasks[tid].render["video"]
                                                   else ()):
            assert (a.task_dir(tid) / name).read_bytes() == (b.task_dir(tid) / name).read_bytes(), (tid, name)
    pages = sorted(p.relative_to(a.root) for p in a.root.rglob("*.html") if "tasks" not in p.parts)
    assert Path("index.html") in pages and Path("study/st/participant/set-1.html") in pages
    assert pages == sorted(p.relative_to(b.root) for p in b.root.rglob("*.html") if "tasks" not in p.parts)
    for p in pages:
        if p == Path("index.html"):
            assert masked_index(a.root / p) == masked_index(b.root / p)
        elif "study" not in p.parts:
            assert (a.root / p).read_text() == (b.root / p).read_text(), p
    # a study package is blinded with a fresh secret at each build (clip names, A/B sides): the same
    # items, trials and tasks behind them, and as many clips
    ka, kb = (json.loads((x.root / "study/st/private/key.json").read_text()) for x in (a, b))
    assert ka["items"] == kb["items"] and ka["secret"] != kb["secret"]

    def trials(key: dict) -> list:
        return sorted((t["kind"], t.get("item"), tuple(sorted((t["left"]["task"], t["right"]["task"]))))
                      for s in key["sets"] for t in s["trials"])
    assert trials(ka) == trials(kb) and trials(ka)
    clips = [len(list((x.root / "study/st/participant/clips").glob("*.mp4"))) for x in (a, b)]
    assert clips[0] == clips[1] > 0
    man = json.loads(b.run_json.read_text())
    assert man["merge"] is True and man["tasks"]["bad"]["status"] == "failed"
    assert "unexpected end of HIERARCHY" in man["tasks"]["bad"]["error"]
    assert all(r["status"] in ("done", "cached") for t, r in man["tasks"].items() if t != "bad")
    st = flowreel("status", str(jf), "--out-root", str(tmp_path / "sl"), "--data-root", str(data_root), "--json")
    assert st.returncode == 1
    s = json.loads(st.stdout)
    assert s["counts"] == {"done": 23, "failed": 1}
    bad = s["tasks"]["bad"]
    assert "unexpected end of HIERARCHY" in bad["error"] and bad["file"].endswith("tasks/bad/error.txt")
    assert bad["log"].endswith(".log") and Path(bad["log"]).is_file()
    assert "bad: failed" in bad["last_line"] and "unexpected end of HIERARCHY" in bad["last_line"]
    assert [j["stage"] for j in s["slurm"]["jobs"]] == ["model:0+model:1", "render", "pages"]
    assert all(j["states"] == {"completed": 1 if j["stage"] == "pages" else 2} for j in s["slurm"]["jobs"])
    text_st = flowreel("status", str(jf), "--out-root", str(tmp_path / "sl"), "--data-root", str(data_root))
    assert "23 done, 1 failed" in text_st.stdout and "bad: " in text_st.stdout


def test_scancel_of_one_member_then_a_rerun_redoes_only_that_member(tmp_path, slurm, data_root):
    jf, job, out, lay, stage = submit_imports(tmp_path, "sc", 4, 0.5, "{kind: slurm, members: 2, max_parallel: 1, "
                                              "retries: 0, cpus: 1}", data_root)
    subprocess.run(["scancel", f"{stage['job_id']}_1"], check=True)  # member 2 (waiting behind %1)
    wait_gone([stage["job_id"]])
    st = json.loads(flowreel("status", str(jf), "--out-root", str(out), "--data-root", str(data_root),
                             "--json").stdout)
    from flowcore.batch.planning import shard_assignment

    assign = shard_assignment(job, 2)
    assert {t for t, v in st["tasks"].items() if v["state"] == "done"} == {t for t in job.tasks if assign[t] == 1}
    kept = {t: lay.task_json(t).stat().st_mtime_ns for t in job.tasks if assign[t] == 1}
    res = flowreel("run", str(jf), "--out-root", str(out), "--data-root", str(data_root), "--no-pages", "--wait")
    assert res.returncode == 0, res.stdout + res.stderr  # --no-pages: the cache decides
    assert read_submission(lay)["indices"] == [1]  # only member 2 was submitted again
    assert all(lay.task_json(t).stat().st_mtime_ns == m for t, m in kept.items())  # member 1 untouched
    st = json.loads(flowreel("status", str(jf), "--out-root", str(out), "--data-root", str(data_root),
                             "--json").stdout)
    assert st["counts"] == {"done": 4}


def test_a_member_killed_mid_task_leaves_nothing_taken_as_done(tmp_path, slurm, data_root):
    jf, job, out, lay, stage = submit_imports(tmp_path, "kl", 6, 1.5, "{kind: slurm, members: 1, retries: 2, cpus: 1}",
                                              data_root)
    ws = job.groups["w"]
    pid = member_pid(jf)
    t0 = time.monotonic()
    while not lay.task_dir(ws[1]).is_dir():  # the member is on its second task
        assert time.monotonic() - t0 < 300
        time.sleep(0.02)
    os.kill(pid, signal.SIGSTOP)  # held there (a fast machine would otherwise finish the slice first)
    # SIGKILL to every process of the member (its script and its flowreel run), as the kernel's OOM
    # killer or a lost node does: nothing can be caught, no retry. (`scancel --signal=KILL` would be a
    # cancel: SIGTERM first, which the member answers by finishing its task.)
    raw = subprocess.run(["squeue", "-h", "-j", f"{stage['job_id']}_0", "-o", "%A"], capture_output=True,
                         text=True, check=True).stdout.split()
    pids = subprocess.run(["scontrol", "listpids", raw[0]], capture_output=True, text=True, check=True).stdout
    pids = [int(line.split()[0]) for line in pids.splitlines()[1:] if line.split() and line.split()[0].isdigit()]
    assert len(pids) >= 2, pids  # the member script and its flowreel run (and that one's workers)
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    wait_gone([stage["job_id"]])
    log = (lay.root / "slurm" / "logs" / f"{stage['file']}-0.log").read_text()
    assert "finishing the current task" not in log and "failed with exit" not in log  # killed, not stopped
    recs = Runner(job, out, default_executor()).survey()
    for tid, r in recs.items():  # done exactly where task.json was written (last, by rename)
        assert (r.status == "cached") == lay.task_json(tid).is_file(), tid
    done = [t for t in ws if recs[t].status == "cached"]
    assert ws[0] in done and len(done) < len(ws)
    st = json.loads(flowreel("status", str(jf), "--out-root", str(out), "--data-root", str(data_root),
                             "--json").stdout)
    assert {t for t, v in st["tasks"].items() if v["state"] == "done"} == set(done)
    assert st["counts"].get("running", 0) == 0 and st["counts"].get("queued", 0) == 0
    kept = {t: lay.motion_npz(t).stat().st_mtime_ns for t in done}
    res = flowreel("run", str(jf), "--out-root", str(out), "--data-root", str(data_root), "--no-pages", "--wait")
    assert res.returncode == 0, res.stdout + res.stderr
    assert all(lay.motion_npz(t).stat().st_mtime_ns == m for t, m in kept.items())  # not redone
    log = (lay.root / "slurm" / "logs" / f"{stage['file']}-0.log").read_text()
    assert f"tasks: {len(done)} cached, {len(ws) - len(done)} done" in log
    ref = flowreel("run", str(jf), "--out-root", str(tmp_path / "ref"), "--data-root", str(data_root),
                   "--executor", "local", "--no-pages", "--jobs", "1")
    assert ref.returncode == 0, ref.stderr
    rl = Layout(job.output_dir(tmp_path / "ref"))
    for tid in ws:  # what was cut is made again, as a clean run makes it
        assert lay.motion_npz(tid).read_bytes() == rl.motion_npz(tid).read_bytes(), tid
        assert lay.motion_bvh(tid).read_bytes() == rl.motion_bvh(tid).read_bytes(), tid
    assert not [f for f in (lay.root / "tasks").rglob("*") if ".tmp" in f.name or f.name.startswith(".flowreel-tmp")]


def test_sigusr1_before_the_time_limit_requeues_the_member_which_then_finishes(tmp_path, slurm, data_root):
    jf, job, out, lay, stage = submit_imports(tmp_path, "rq", 12, 1.5, "{kind: slurm, members: 1, retries: 0, cpus: 1}",
                                              data_root)
    member = f"{stage['job_id']}_0"
    pid = member_pid(jf)
    t0 = time.monotonic()
    while not lay.task_json(job.groups["w"][0]).is_file():
        assert time.monotonic() - t0 < 300
        time.sleep(0.02)
    # Held still (SIGSTOP) while the signal travels, so it lands mid-job however fast the tasks are:
    # a fast machine finished every task before scancel's signal arrived otherwise.
    os.kill(pid, signal.SIGSTOP)
    try:
        subprocess.run(["scancel", "--signal=USR1", "--batch", member], check=True)  # as --signal=B:USR1@120 does
        time.sleep(1)   # the batch shell's trap forwards it to the (stopped) member: pending there
    finally:
        os.kill(pid, signal.SIGCONT)
    assert not all(lay.task_json(t).is_file() for t in job.groups["w"]), "every task was done before the stop"
    t0 = time.monotonic()
    while True:  # requeued: pending again (Slurm holds a requeued job back a while; release it now)
        v = slurm_states([stage["job_id"]]).get((stage["job_id"], 0), {})
        if v.get("state") == "PENDING" and v.get("restarts") == "1":
            break
        assert v.get("state") in ACTIVE and time.monotonic() - t0 < 300, v
        time.sleep(0.2)
    # Started again in the same second as the requeue, slurmd refuses the job ("Job credential
    # revoked": it compares whole seconds) and Slurm marks it FAILED; Slurm's own delay avoids that.
    time.sleep(2)
    subprocess.run(["scontrol", "update", f"JobId={member}", "StartTime=now"], check=True)
    wait_gone([stage["job_id"]])
    logf = lay.root / "slurm" / "logs" / f"{stage['file']}-0.log"
    t0 = time.monotonic()   # under load scontrol can report the job gone before the restart's log lands
    while not logf.read_text().rstrip().endswith("done") and time.monotonic() - t0 < 300:
        if time.monotonic() - t0 > 10:
            subprocess.run(["scontrol", "update", f"JobId={member}", "StartTime=now"], capture_output=True)
            subprocess.run(["scontrol", "release", member], capture_output=True)
        time.sleep(1)
    log = logf.read_text()
    log += f"\n[test: slurm says {slurm_states([stage['job_id']])}]"
    assert "SIGUSR1: finishing the current task" in log and "exit 75: requeued" in log
    assert "(restart 1)" in log and f"stage {stage['name']}: done" in log, log
    assert all(lay.task_json(t).is_file() for t in job.tasks)
