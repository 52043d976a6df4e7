"""`flowreel study serve` as a real server (uvicorn in a subprocess on a free 127.0.0.1 port):
participants over HTTP, balanced sets, idempotent answers, resume, platforms and screen-outs,
hostile requests (4xx and nothing stored), rate limits, kill -9 mid-load losing no acknowledged
answer, `study analyze --db` reproducing the answers, and `study export --format csv`.

The study is jobs/user-study.yaml (its real plan: 3 sets, 4 items, 3 criteria) built with flat-colour
stand-in clips, so no model runs; without ../shared/data an equivalent inline job is used."""

from __future__ import annotations

import csv
import json
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from flowcore.base.errors import InputError
from flowcore.batch import study as S
from flowcore.batch.study_server import RateLimiter, resolve_public
from flowcore.batch.study_server_client import (Client, Outcome, build_stand_in_study, free_port, run_participant,
                                                start_server)
from flowcore.batch.study_server_platforms import PlatformError, StudyPlatform, outcome_target, read_arrival

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
PROLIFIC = {"name": "prolific", "completion_code": "C0MPLETE", "screen_out_code": "SCREENED",
            "attention_fail": "screen_out"}
INLINE_JOB = """
name: zqserve
tasks:
  - {id: s1, kind: import, source: m.bvh, prompt: a person walks, method: source}
  - {id: s2, kind: import, source: m.bvh, prompt: a person waves, method: source}
  - {id: o1, kind: import, source: m.bvh, method: ours}
  - {id: o2, kind: import, source: m.bvh, method: ours}
  - {id: r1, kind: import, source: m.bvh, method: regenerate}
  - {id: r2, kind: import, source: m.bvh, method: regenerate}
study:
  id: edit-study
  sets: 3
  attention: {criteria: [quality]}
  items:
    - {source: s1, a: o1, b: r1}
    - {source: s2, a: r2, b: o2}
"""


def job_file(tmp: Path) -> tuple[Path, Path | None]:
    """jobs/user-study.yaml with ../shared/data, else the inline job (same shape, fewer items)."""
    if (DATA / "bandai2" / "data").is_dir():
        return ROOT / "jobs" / "user-study.yaml", DATA
    (tmp / "m.bvh").write_text("HIERARCHY\n")
    (tmp / "zqserve.yaml").write_text(INLINE_JOB)
    return tmp / "zqserve.yaml", None


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    root = tmp_path_factory.mktemp("serve")
    jf, data_root = job_file(root)
    _, pkg = build_stand_in_study(jf, root / "study", platform=PROLIFIC, data_root=data_root)
    return root / "study", S.load_key(pkg.key_path)


class Server:
    """A `flowreel study serve` subprocess on a free port (stopped with SIGTERM, or kill -9)."""

    def __init__(self, study_dir: Path, db: Path, extra=("--rate", "0")):
        self.study_dir, self.db, self.extra = study_dir, db, tuple(extra)
        self.port = free_port()
        self.log = db.with_suffix(".log")
        self.proc = start_server(study_dir, db, self.port, self.extra, log=self.log)

    def restart(self) -> None:
        self.proc = start_server(self.study_dir, self.db, self.port, self.extra, log=self.log)

    def kill9(self) -> None:
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)


@pytest.fixture(scope="module")
def server(study, tmp_path_factory):
    sdir, _ = study
    srv = Server(sdir, tmp_path_factory.mktemp("db") / "answers.sqlite")
    yield srv
    srv.stop()


def chooser(key: dict, prefer=lambda s, item, c: "ours", fail: str | None = None):
    """Answers like a participant who prefers `prefer(set, item, criterion)` and passes the
    attention checks (unless `fail`: 'obvious' picks the frozen clip)."""
    trials, _ = S.key_trials(key)

    def choose(s: int, tid: str, c: str) -> str:
        t = trials[tid]
        if t["kind"] == "obvious":
            return t["expected"] if fail != "obvious" else ("B" if t["expected"] == "A" else "A")
        item = t["item"] if t["kind"] == "item" else trials[t["repeat_of"]]["item"]
        return "A" if t["left"]["method"] == prefer(s, item, c) else "B"

    return choose


def rows(db: Path, sql: str, args=()) -> list:
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        return con.execute(sql, args).fetchall()
    finally:
        con.close()


def n_answers(db: Path) -> int:
    return rows(db, "SELECT COUNT(*) FROM answers")[0][0]


# ------------------------------------------------------------------------------------------------
# participants
# ------------------------------------------------------------------------------------------------

def test_participant_finishes_and_is_sent_to_prolific_with_the_completion_code(server, study):
    _, key = study
    out = run_participant("127.0.0.1", server.port, key["token"],
                          {"PROLIFIC_PID": "pp-one", "STUDY_ID": "st1", "SESSION_ID": "se1", "junk": "x"},
                          chooser(key))
    n_trials = len(key["sets"][out.set_no - 1]["trials"])
    assert len(out.acked) == n_trials * len(key["criteria"])
    assert out.final["status"] == "completed"
    assert out.final["outcome"]["redirect"] == "https://app.prolific.com/submissions/complete?cc=C0MPLETE"
    assert out.final["outcome"]["code"] == "C0MPLETE"
    (pid, params, status), = rows(server.db, "SELECT platform_id, params, status FROM participants "
                                             "WHERE platform_id = 'pp-one'")
    assert status == "completed"
    assert json.loads(params) == {"PROLIFIC_PID": "pp-one", "STUDY_ID": "st1", "SESSION_ID": "se1"}  # junk dropped
    stored = rows(server.db, "SELECT a.trial, a.criterion, a.choice FROM answers a JOIN participants p "
                             "ON p.id = a.participant WHERE p.platform_id = 'pp-one'")
    assert sorted(stored) == sorted(out.acked)


def test_answers_are_idempotent_and_a_returning_participant_resumes(server, study):
    _, key = study
    c = Client("127.0.0.1", server.port)
    params = {"PROLIFIC_PID": "pp-resume"}
    st, d = c.post("session", {"study": key["token"], "params": params})
    assert st == 200 and d["status"] == "active" and d["answers"] == {}
    session, set_no = d["session"], d["set"]
    trials = key["sets"][set_no - 1]["trials"]
    body = {"study": key["token"], "session": session, "trial": trials[0]["trial"],
            "choices": {c_["id"]: "A" for c_ in key["criteria"]}, "time_ms": 1200}
    before = n_answers(server.db)
    for _ in range(3):  # a double click and a retry
        st, d = c.post("answer", body)
        assert st == 200
    assert n_answers(server.db) == before + len(key["criteria"])
    # changing one answer updates it in place and counts a revision
    st, d = c.post("answer", {**body, "choices": {"quality": "B"}})
    assert st == 200 and d["changed"] == 1 and d["stored"] == 0
    assert n_answers(server.db) == before + len(key["criteria"])
    # the platform sends the same person back (reload, other device): same session, set and answers
    st, d = c.post("session", {"study": key["token"], "params": params})
    assert st == 200 and d["session"] == session and d["set"] == set_no
    assert d["answers"] == {trials[0]["trial"]: {**{c_["id"]: "A" for c_ in key["criteria"]}, "quality": "B"}}
    # a browser resuming its own session with another participant's URL does not take it over
    st, d = c.post("session", {"study": key["token"], "params": {"PROLIFIC_PID": "pp-other"}, "resume": session})
    assert st == 200 and d["session"] != session
    # finishing early is refused, nothing is marked finished
    st, d = c.post("finish", {"study": key["token"], "session": session})
    assert st == 409 and d["missing"] > 0
    c.close()


def test_sets_are_assigned_balanced_by_completed_sets(study, tmp_path):
    sdir, key = study
    srv = Server(sdir, tmp_path / "balance.sqlite")
    try:
        n_sets = len(key["sets"])
        outs = [run_participant("127.0.0.1", srv.port, key["token"], {"PROLIFIC_PID": f"bal{k}"}, chooser(key))
                for k in range(2 * n_sets)]
    finally:
        srv.stop()
    counts = {s: sum(o.set_no == s for o in outs) for s in range(1, n_sets + 1)}
    assert counts == {s: 2 for s in range(1, n_sets + 1)}


def test_failed_attention_check_screens_out_with_the_screen_out_code(server, study):
    _, key = study
    out = run_participant("127.0.0.1", server.port, key["token"], {"PROLIFIC_PID": "pp-bad"},
                          chooser(key, fail="obvious"))
    assert out.final["status"] == "screened_out"
    assert out.final["outcome"]["redirect"].endswith("cc=SCREENED")
    (reasons,), = rows(server.db, "SELECT reasons FROM participants WHERE platform_id = 'pp-bad'")
    assert "frozen" in reasons
    # finished: later answers are refused and the participant is sent to the same place again
    c = Client("127.0.0.1", server.port)
    st, d = c.post("session", {"study": key["token"], "params": {"PROLIFIC_PID": "pp-bad"}})
    assert d["status"] == "screened_out" and d["outcome"]["code"] == "SCREENED"
    st, d = c.post("answer", {"study": key["token"], "session": d["session"],
                              "trial": key["sets"][out.set_no - 1]["trials"][0]["trial"], "choices": {"quality": "A"}})
    assert st == 409
    c.close()


def test_platform_parameters_and_targets():
    pro = StudyPlatform.model_validate(PROLIFIC)
    with pytest.raises(PlatformError, match="PROLIFIC_PID"):
        read_arrival(pro, {})
    with pytest.raises(PlatformError, match="not a valid value"):
        read_arrival(pro, {"PROLIFIC_PID": "<script>"})
    mt = StudyPlatform.model_validate("mturk")
    assert read_arrival(mt, {"assignmentId": "ASSIGNMENT_ID_NOT_AVAILABLE", "hitId": "h"}).preview
    with pytest.raises(PlatformError, match="MTurk host"):
        read_arrival(mt, {"workerId": "w", "assignmentId": "a", "turkSubmitTo": "https://evil.example"})
    arr = read_arrival(mt, {"workerId": "w1", "assignmentId": "a1", "hitId": "h1",
                            "turkSubmitTo": "https://workersandbox.mturk.com"})
    t = outcome_target(mt, "completed", arr.platform_id, arr.params)
    assert t["mturk"] == {"action": "https://workersandbox.mturk.com/mturk/externalSubmit", "assignmentId": "a1",
                          "outcome": "completed"}
    sona = StudyPlatform.model_validate({"name": "sona", "completion_url":
                                         "https://x.sona-systems.com/webstudy_credit.aspx?survey_code={participant}"})
    assert outcome_target(sona, "completed", "12 34", {})["redirect"].endswith("survey_code=12%2034")
    link = StudyPlatform.model_validate("link")
    assert read_arrival(link, {}).platform_id is None
    for bad in ({"name": "prolific"}, {"name": "sona"}, {"name": "link", "completion_url": "http://evil.example/x"},
                {"name": "link", "completion_code": "has space"}, {"name": "nope"}):
        with pytest.raises(ValueError):
            StudyPlatform.model_validate(bad)


def test_platform_comes_from_the_job_and_is_validated_there(tmp_path):
    from flowcore.base.errors import JobError
    from flowcore.batch.jobs import load_job

    (tmp_path / "m.bvh").write_text("HIERARCHY\n")
    text = INLINE_JOB.replace("  sets: 3\n", "  sets: 3\n  platform: {name: prolific, completion_code: ABC123}\n")
    (tmp_path / "j.yaml").write_text(text)
    job = load_job(tmp_path / "j.yaml")
    assert S.study_platform(job, job.studies[0])["completion_code"] == "ABC123"
    (tmp_path / "bad.yaml").write_text(text.replace("completion_code: ABC123", "completion_cod: ABC123"))
    with pytest.raises(JobError, match=r"bad.yaml:\d+:\d+: study.platform"):
        load_job(tmp_path / "bad.yaml")


def test_mturk_submit_page_escapes_and_posts_to_mturk(tmp_path):
    jf, data_root = job_file(tmp_path)
    _, pkg = build_stand_in_study(jf, tmp_path / "mt", platform={"name": "mturk"}, data_root=data_root)
    key = S.load_key(pkg.key_path)
    srv = Server(tmp_path / "mt", tmp_path / "mt.sqlite")
    try:
        params = {"workerId": "W1", "assignmentId": "A/1+x", "hitId": "H1",
                  "turkSubmitTo": "https://workersandbox.mturk.com"}
        out = run_participant("127.0.0.1", srv.port, key["token"], params, chooser(key))
        target = out.final["outcome"]["redirect"]
        assert target.startswith("mturk-submit?session=")
        st, html, headers = Client("127.0.0.1", srv.port).get("/" + target)
        assert st == 200 and b'action="https://workersandbox.mturk.com/mturk/externalSubmit"' in html
        assert b'name="assignmentId" value="A/1+x"' in html
        assert "frame-ancestors https://www.mturk.com https://workersandbox.mturk.com" in headers["content-security-policy"]
        assert Client("127.0.0.1", srv.port).get("/mturk-submit?session=" + "x" * 30)[0] == 404
        st, d = Client("127.0.0.1", srv.port).post("session", {"study": key["token"], "params": {
            "assignmentId": "ASSIGNMENT_ID_NOT_AVAILABLE", "hitId": "H1"}})
        assert st == 200 and d == {"preview": True, "platform": "mturk"}
    finally:
        srv.stop()


# ------------------------------------------------------------------------------------------------
# security
# ------------------------------------------------------------------------------------------------

def test_hostile_requests_are_refused_with_4xx_and_store_nothing(server, study):
    sdir, key = study
    c = Client("127.0.0.1", server.port)
    st, d = c.post("session", {"study": key["token"], "params": {"PROLIFIC_PID": "pp-hostile"}})
    session, set_no = d["session"], d["set"]
    own = key["sets"][set_no - 1]["trials"][0]["trial"]
    other = key["sets"][set_no % len(key["sets"])]["trials"][0]["trial"]
    ok = {"study": key["token"], "session": session, "trial": own, "choices": {"quality": "A"}}
    before = rows(server.db, "SELECT COUNT(*) FROM answers")[0][0], rows(server.db, "SELECT COUNT(*) FROM participants")[0][0]
    cases = [
        (b"{" + b" " * 5000 + b"}", 413),                       # oversized
        (b'{"study": ', 422),                                    # malformed JSON
        (b"[1, 2]", 422),                                        # not an object
        ({**ok, "choices": {"quality": "C"}}, 422),              # wrong value
        ({**ok, "choices": {"quality": 1}}, 422),                # wrong type
        ({**ok, "choices": {}}, 422),                            # empty
        ({**ok, "time_ms": "12"}, 422),                          # a string for a number
        ({**ok, "time_ms": -1}, 422),
        ({**ok, "extra": "<script>alert(1)</script>"}, 422),     # unknown field
        ({**ok, "choices": {"no_such_criterion": "A"}}, 422),
        ({**ok, "trial": "t" + "0" * 12}, 403),                  # unknown trial
        ({**ok, "trial": other}, 403),                           # a trial of another set
        ({**ok, "trial": "../../etc"}, 422),
        ({**ok, "study": "s" + "0" * 12}, 403),                  # unknown study token
        ({**ok, "session": "A" * 30}, 401),                      # unknown session
    ]
    for body, want in cases:
        st, d = c.post("answer", body)
        assert st == want, (body if isinstance(body, dict) else body[:40], st, d)
        assert "<script>" not in json.dumps(d)                   # nothing sent is echoed
    assert c.post("answer", json.dumps(ok).encode(), content_type="text/plain")[0] == 415
    assert c.post("nope", ok)[0] == 404
    assert c.get("/api/answer")[0] == 405
    st, d = c.post("session", {"study": key["token"], "params": {"PROLIFIC_PID": "x" * 300}})
    assert st == 422
    st, d = c.post("session", {"study": key["token"], "params": {f"p{k}": "v" for k in range(40)}})
    assert st == 422
    after = rows(server.db, "SELECT COUNT(*) FROM answers")[0][0], rows(server.db, "SELECT COUNT(*) FROM participants")[0][0]
    assert after == before
    c.close()


def test_key_database_and_paths_outside_the_participant_folder_are_never_served(server, study, tmp_path):
    sdir, key = study
    c = Client("127.0.0.1", server.port)
    assert c.get("/")[0] == 200 and c.get("/set-1.html")[0] == 200
    st, page, headers = c.get("/set-1.html")
    assert "default-src 'none'" in headers["content-security-policy"]
    assert "frame-ancestors 'none'" in headers["content-security-policy"]
    assert headers["x-content-type-options"] == "nosniff"
    st, body, headers = c.get("/favicon.ico")  # browsers ask for it: an empty answer, not a file
    assert (st, body) == (204, b"") and "default-src 'none'" in headers["content-security-policy"]
    secret = key["secret"].encode()
    for path in ["/private/key.json", "/../private/key.json", "/%2e%2e/private/key.json", "/..%2fprivate/key.json",
                 "/clips/../../private/key.json", "/clips/..%2f..%2fprivate%2fkey.json", "/%2e%2e%2fprivate%2fkey.json",
                 "/answers.sqlite", "/" + str(server.db), "//etc/passwd", "/clips/%2e%2e/%2e%2e/private/key.json",
                 "/index.html%00.png", "/.hidden.html", "/clips/", "/assets", "/..\\private\\key.json",
                 "/private%5ckey.json", "/set-1.html/..", "/%252e%252e/private/key.json"]:
        st, body, _ = c.get(path)
        assert st in (400, 404), (path, st)
        assert secret not in body
    # the same with a raw socket (no client-side normalisation of the request line)
    import socket

    for target in ("/../private/key.json", "/clips/../../private/key.json", "../private/key.json"):
        with socket.create_connection(("127.0.0.1", server.port)) as s:
            s.sendall(f"GET {target} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n".encode())
            got = b""
            while chunk := s.recv(65536):
                got += chunk
        assert secret not in got and not got.startswith(b"HTTP/1.1 200"), (target, got[:80])
    # a symlink out of the folder is refused by resolve_public
    (sdir / "participant" / "clips" / "link.mp4").symlink_to(sdir / "private" / "key.json")
    try:
        assert resolve_public(sdir / "participant", "clips/link.mp4") is None
        assert c.get("/clips/link.mp4")[0] == 404
    finally:
        (sdir / "participant" / "clips" / "link.mp4").unlink()
    # a database or key inside the participant folder is refused at start
    from flowcore.batch.study_server import ServerConfig, StudyApp

    with pytest.raises(InputError, match="must not lie inside the participant folder"):
        StudyApp(ServerConfig(sdir, sdir / "participant" / "a.sqlite", sdir / "private" / "key.json",
                              StudyPlatform.model_validate(PROLIFIC)))
    c.close()


def test_rate_limit_per_address(study, tmp_path):
    sdir, key = study
    srv = Server(sdir, tmp_path / "rate.sqlite", extra=("--rate", "1"))
    try:
        c = Client("127.0.0.1", srv.port)
        codes = [c.post("hello", {"study": key["token"]})[0] for _ in range(40)]
        c.close()
    finally:
        srv.stop()
    assert codes[0] == 200 and 429 in codes
    rl = RateLimiter(rate=2, burst=3)
    assert [rl.allow("a", now=0.0) for _ in range(4)] == [True, True, True, False]
    assert rl.allow("b", now=0.0) and rl.allow("a", now=0.5)  # per address; refills at 2/s


def test_rate_limits_follow_x_forwarded_for_only_from_the_trusted_proxy(study, tmp_path):
    """Behind a proxy every request comes from the proxy's address: the limits must be per client
    (X-Forwarded-For), but only a trusted proxy may say who the client is. --rate 0.01 refills one
    request per 100 s, so the burst (10) is all a client gets during the test."""
    sdir, key = study
    body = json.dumps({"study": key["token"]}).encode()

    def hello(c: Client, client_addr: str) -> int:
        return c._request("POST", "/api/hello", body, {"Content-Type": "application/json",
                                                        "X-Forwarded-For": client_addr})[0]

    got = {}
    for name, extra in (("trusted", ()), ("untrusted", ("--trusted-proxy", "192.0.2.1"))):
        srv = Server(sdir, tmp_path / f"{name}.sqlite", extra=("--rate", "0.01", *extra))
        try:
            c = Client("127.0.0.1", srv.port)
            first = [hello(c, "203.0.113.1") for _ in range(11)]
            got[name] = (first, hello(c, "203.0.113.2"))
            c.close()
        finally:
            srv.stop()
    for name, (first, other) in got.items():
        assert first == [200] * 10 + [429], (name, first)
    assert got["trusted"][1] == 200  # another client behind the same proxy has its own bucket
    assert got["untrusted"][1] == 429  # an untrusted X-Forwarded-For is ignored: the same address


# ------------------------------------------------------------------------------------------------
# durability
# ------------------------------------------------------------------------------------------------

def test_kill_9_during_load_loses_no_acknowledged_answer(study, tmp_path):
    sdir, key = study
    srv = Server(sdir, tmp_path / "kill.sqlite")
    n = 24
    outs = [Outcome() for _ in range(n)]
    errors: list[str] = []
    total = n * len(key["sets"][0]["trials"]) * len(key["criteria"])

    def worker(k: int) -> None:
        try:
            run_participant("127.0.0.1", srv.port, key["token"], {"PROLIFIC_PID": f"kill{k}"}, chooser(key),
                            timeout_s=90, out=outs[k])
        except Exception as exc:  # noqa: BLE001 - reported below
            errors.append(f"{k}: {exc}")

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(n)]
    for t in threads:
        t.start()
    try:
        end = time.monotonic() + 60
        while sum(len(o.acked) for o in outs) < total // 3 and time.monotonic() < end:
            time.sleep(0.005)
        acked_before = sum(len(o.acked) for o in outs)
        srv.kill9()
        srv.restart()
        for t in threads:
            t.join(120)
    finally:
        srv.stop()
    assert not errors, errors
    assert 0 < acked_before < total
    stored = rows(srv.db, "SELECT p.platform_id, a.trial, a.criterion, a.choice FROM answers a "
                          "JOIN participants p ON p.id = a.participant")
    want = {(f"kill{k}", *a) for k, o in enumerate(outs) for a in o.acked}
    assert len(stored) == len(set(stored))  # no duplicates
    assert want <= set(stored)
    assert rows(srv.db, "SELECT COUNT(*) FROM participants WHERE status = 'completed'")[0][0] == n
    assert rows(srv.db, "PRAGMA integrity_check")[0][0] == "ok"


# ------------------------------------------------------------------------------------------------
# analysis and export
# ------------------------------------------------------------------------------------------------

def test_analyze_db_reproduces_the_answers_preferences(study, tmp_path):
    sdir, key = study
    srv = Server(sdir, tmp_path / "an.sqlite")
    items = sorted(it["item"] for it in key["items"])

    def prefer(k):
        # accuracy: always ours; preservation: ours for even participants; quality: ours on the first item only
        return lambda s, item, c: {"accuracy": "ours", "preservation": "ours" if k % 2 == 0 else "regenerate",
                                   "quality": "ours" if item == items[0] else "regenerate"}.get(c, "ours")

    try:
        outs = [run_participant("127.0.0.1", srv.port, key["token"], {"PROLIFIC_PID": f"+an{k}@x"},
                                chooser(key, prefer(k))) for k in range(9)]
        bad = run_participant("127.0.0.1", srv.port, key["token"], {"PROLIFIC_PID": "an-bad"},
                              chooser(key, fail="obvious"))
        run_participant("127.0.0.1", srv.port, key["token"], {"PROLIFIC_PID": "an-quit"}, chooser(key), stop_after=2)
    finally:
        srv.stop()
    assert bad.final["status"] == "screened_out"
    # what the answers say, counted here from the client side
    trials, _ = S.key_trials(key)
    crit = [c["id"] for c in key["criteria"]]
    expect = {c: [0, 0] for c in crit}
    for o in outs:
        for tid, c, ch in o.acked:
            t = trials[tid]
            if t["kind"] == "item":
                expect[c][0] += (t["left"] if ch == "A" else t["right"])["method"] == "ours"
                expect[c][1] += 1
    res = subprocess.run([sys.executable, "-m", "flowcore.cli.main", "study", "analyze", "--db", str(srv.db),
                          "--key", str(sdir / "private" / "key.json"), "--out", str(tmp_path / "res")],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    summary = json.loads((tmp_path / "res" / "summary.json").read_text())
    parts = {p["participant"]: p for p in summary["participants"]["list"]}
    assert summary["participants"]["included"] == 9
    assert not parts["an-bad"]["included"] and not parts["an-quit"]["included"]
    assert parts["an-quit"]["reasons"] == ["did not finish the set"]
    assert summary["hosted"]["status"] == {"completed": 9, "screened_out": 1, "active": 1}
    assert summary["hosted"]["attention_pass_rate"] == pytest.approx(9 / 10)
    assert summary["hosted"]["completion_s"]["n"] == 10
    (cmp,) = summary["comparisons"]
    for c in crit:
        d = cmp["criteria"][c]
        assert [d["wins"]["ours"], d["n"]] == expect[c], c
    assert cmp["criteria"]["accuracy"]["share"]["ours"] == 1.0
    # the same numbers as the file-based analysis of the same answers
    resp = [S.Response(f"+an{k}@x", o.set_no, key["token"], {}, "client") for k, o in enumerate(outs)]
    for r, o in zip(resp, outs):
        for tid, c, ch in o.acked:
            r.answers.setdefault(tid, {})[c] = ch
    ref = S.analyze(resp, key)
    assert ref["comparisons"] == summary["comparisons"]
    page = (tmp_path / "res" / "results.html").read_text()
    assert "Hosted study" in page and "completion_times.png" in page
    for f in ("preference.png", "completion_times.png", "judgments.csv", "participants.csv", "preferences.csv"):
        assert (tmp_path / "res" / f).stat().st_size > 0
    with open(tmp_path / "res" / "judgments.csv", newline="") as fh:
        jrows = list(csv.DictReader(fh))
    assert len(jrows) == sum(len(o.acked) for o in outs) + len(bad.acked) + 2 * len(crit)
    assert {r["participant"] for r in jrows} >= {f"'+an{k}@x" for k in range(9)}  # no spreadsheet formulas
    with open(tmp_path / "res" / "preferences.csv", newline="") as fh:
        prefs = {r["criterion"]: r for r in csv.DictReader(fh)}
    assert float(prefs["accuracy"]["share_1"]) == (1.0 if prefs["accuracy"]["method_1"] == "ours" else 0.0)


def test_analyze_db_report_escapes_participant_text(study, tmp_path):
    """The report shows participant ids from the database and from downloaded files: markup in them
    is shown as text. (The server refuses such ids at arrival; the page must not rely on that.)"""
    from flowcore.batch.study_server_db import StudyDB

    sdir, key = study
    choose = chooser(key)
    crit = [c["id"] for c in key["criteria"]]
    db = StudyDB(tmp_path / "esc.sqlite", key["token"])
    p, _ = db.arrive("prolific", "<img src=x onerror=alert(1)>", {}, len(key["sets"]), "e" * 32)
    for t in key["sets"][p.set_no - 1]["trials"]:
        db.record(p.id, t["trial"], {c: choose(p.set_no, t["trial"], c) for c in crit}, 900)
    db.finish(p.id, "completed", [])
    db.close()
    set1 = key["sets"][0]["trials"]
    (tmp_path / "f.json").write_text(json.dumps({
        "format": S.RESPONSE_FORMAT, "study": key["token"], "set": 1, "participant": "<script>alert(2)</script>",
        "answers": [{"trial": t["trial"], "criterion": c, "choice": choose(1, t["trial"], c)} for t in set1
                    for c in crit]}))
    res = subprocess.run([sys.executable, "-m", "flowcore.cli.main", "study", "analyze", str(tmp_path / "f.json"),
                          "--db", str(tmp_path / "esc.sqlite"), "--key", str(sdir / "private" / "key.json"),
                          "--out", str(tmp_path / "res")], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    page = (tmp_path / "res" / "results.html").read_text()
    assert "&lt;img src=x onerror=alert(1)&gt;" in page and "<img src=x" not in page
    assert "&lt;script&gt;alert(2)&lt;/script&gt;" in page and "<script>alert" not in page
    summary = json.loads((tmp_path / "res" / "summary.json").read_text())
    assert summary["participants"]["included"] == 2


def test_export_csv_lists_every_trial_with_its_clips_and_is_blind(study, tmp_path):
    sdir, key = study
    res = subprocess.run([sys.executable, "-m", "flowcore.cli.main", "study", "export", str(sdir), "--format", "csv",
                          "--out", str(tmp_path / "ex")], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    with open(tmp_path / "ex" / "trials.csv", newline="") as fh:
        trows = list(csv.DictReader(fh))
    assert len(trows) == sum(len(s["trials"]) for s in key["sets"])
    by_trial = {t["trial"]: (s["set"], k + 1) for s in key["sets"] for k, t in enumerate(s["trials"])}
    for r in trows:
        assert by_trial[r["trial"]] == (int(r["set"]), int(r["position"]))
        assert (tmp_path / "ex" / r["clip"]).is_file()
        assert not r["source_clip"] or (tmp_path / "ex" / r["source_clip"]).is_file()
        assert (r["left"], r["right"], r["study"]) == ("A", "B", key["token"])
    with open(tmp_path / "ex" / "criteria.csv", newline="") as fh:
        assert [r["criterion"] for r in csv.DictReader(fh)] == [c["id"] for c in key["criteria"]]
    text = (tmp_path / "ex" / "trials.csv").read_text().lower()
    for word in ("ours", "regenerate", "method", "obvious", "repeat_of", key["secret"]):
        assert word not in text
