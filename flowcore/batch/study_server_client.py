"""A scripted participant for `flowreel study serve`: the load benchmark, the tests and a
researcher's smoke check of a deployment use it (stdlib only: http.client, keep-alive).

`run_participant` does what the survey pages do: POST api/session with the platform's URL
parameters, GET the assigned set page and read its trial list from the embedded survey data,
POST api/answer once per trial (retrying on 429/5xx/connection errors, as survey.js does), then
POST api/finish. Every acknowledged answer (HTTP 200) is recorded with its latency, so a caller can
check afterwards that the database holds each of them exactly once.
"""

from __future__ import annotations

import http.client
import json
import os
import re
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence

DATA_RE = re.compile(rb'<script type="application/json" id="survey-data">(.*?)</script>', re.S)
Chooser = Callable[[int, str, str], str]  # (set, trial id, criterion) -> "A" | "B"


class Client:
    """One keep-alive HTTP/1.1 connection to the study server (reconnects after an error)."""

    def __init__(self, host: str, port: int, timeout_s: float = 30.0):
        self.host, self.port, self.timeout_s = host, port, timeout_s
        self.con: http.client.HTTPConnection | None = None

    def _request(self, verb: str, path: str, body: bytes | None, headers: Mapping[str, str]) -> tuple[int, bytes, dict]:
        for attempt in range(2):
            if self.con is None:
                self.con = http.client.HTTPConnection(self.host, self.port, timeout=self.timeout_s)
            try:
                self.con.request(verb, path, body=body, headers=dict(headers))
                r = self.con.getresponse()
                data = r.read()
                return r.status, data, {k.lower(): v for k, v in r.getheaders()}
            except (http.client.HTTPException, OSError):
                self.close()
                if attempt:
                    raise
        raise AssertionError("unreachable")

    def get(self, path: str) -> tuple[int, bytes, dict]:
        return self._request("GET", path, None, {})

    def post(self, name: str, body: Mapping | bytes, content_type: str = "application/json") -> tuple[int, dict | None]:
        raw = body if isinstance(body, bytes) else json.dumps(body).encode()
        status, data, headers = self._request("POST", "/api/" + name, raw, {"Content-Type": content_type})
        try:
            return status, json.loads(data) if headers.get("content-type", "").startswith("application/json") else None
        except ValueError:
            return status, None

    def close(self) -> None:
        if self.con is not None:
            self.con.close()
            self.con = None


@dataclass
class Outcome:
    """What one scripted participant did: set, acknowledged answers (trial, criterion, choice),
    request latencies (s) of the answers, retries and the final state."""

    set_no: int = 0
    session: str = ""
    acked: list[tuple[str, str, str]] = field(default_factory=list)
    latencies: list[float] = field(default_factory=list)
    retries: int = 0
    final: dict = field(default_factory=dict)


def _retrying(client: Client, name: str, body: Mapping, out: Outcome, deadline: float) -> tuple[int, dict | None]:
    delay = 0.05
    while True:
        try:
            status, d = client.post(name, body)
        except OSError:
            status, d = 0, None
        if status not in (0, 429, 500, 502, 503, 504) or time.monotonic() > deadline:
            return status, d
        out.retries += 1
        time.sleep(delay)
        delay = min(2.0, delay * 2)


def set_trials(client: Client, page: str) -> dict:
    """The survey data of a set page (what survey.js reads)."""
    status, html, _ = client.get("/" + page)
    m = DATA_RE.search(html) if status == 200 else None
    if m is None:
        raise RuntimeError(f"GET /{page}: status {status}, no survey data")
    return json.loads(m.group(1))


def run_participant(host: str, port: int, study: str, params: Mapping[str, str], choose: Chooser,
                    finish: bool = True, timeout_s: float = 120.0, stop_after: int | None = None,
                    out: Outcome | None = None) -> Outcome:
    """Arrive, answer every trial of the assigned set (or only `stop_after` of them), finish.
    `out` (optional) is filled as the participant goes, so another thread can watch the progress."""
    out = Outcome() if out is None else out
    deadline = time.monotonic() + timeout_s
    client = Client(host, port)
    try:
        status, d = _retrying(client, "session", {"study": study, "params": dict(params)}, out, deadline)
        if status != 200 or not d:
            raise RuntimeError(f"api/session: {status} {d}")
        out.set_no, out.session = d["set"], d["session"]
        data = set_trials(client, d["page"])
        crit = [c["id"] for c in data["criteria"]]
        for k, t in enumerate(data["trials"]):
            if stop_after is not None and k >= stop_after:
                return out
            choices = {c: choose(out.set_no, t["id"], c) for c in crit}
            t0 = time.perf_counter()
            status, d = _retrying(client, "answer", {"study": study, "session": out.session, "trial": t["id"],
                                                     "choices": choices, "time_ms": 1000 + k}, out, deadline)
            out.latencies.append(time.perf_counter() - t0)
            if status != 200:
                raise RuntimeError(f"api/answer: {status} {d}")
            out.acked += [(t["id"], c, ch) for c, ch in choices.items()]
        if finish:
            status, d = _retrying(client, "finish", {"study": study, "session": out.session}, out, deadline)
            if status != 200 or not d:
                raise RuntimeError(f"api/finish: {status} {d}")
            out.final = d
        return out
    finally:
        client.close()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(study_dir: Path, db: Path, port: int, extra: Sequence[str] = (), timeout_s: float = 180.0,
                 log: Path | None = None) -> subprocess.Popen:
    """`flowreel study serve` in a subprocess, returned once it answers GET / (or raises with its log).
    `timeout_s` is generous: on a loaded machine (the project's 2 shared cores) the imports alone
    have taken tens of seconds."""
    cmd = [sys.executable, "-m", "flowcore.cli.main", "study", "serve", str(study_dir), "--port", str(port),
           "--db", str(db), *extra]
    sink = open(log, "ab") if log else subprocess.DEVNULL
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(cmd, stdout=sink, stderr=subprocess.STDOUT, env=env)
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if proc.poll() is not None:
            tail = log.read_text(errors="replace")[-2000:] if log else ""
            raise RuntimeError(f"study server exited {proc.returncode}: {tail}")
        probe = Client("127.0.0.1", port, timeout_s=2)
        try:
            if probe.get("/")[0] == 200:
                return proc
        except OSError:
            pass
        finally:
            probe.close()
        time.sleep(0.1)
    proc.kill()
    raise RuntimeError(f"study server did not answer within {timeout_s:.0f} s")


class FlatPanel:
    """A stand-in clip panel: one flat colour per method and a white bar sweeping right (so the
    obvious-pair check still has a moving and a frozen side). Builds a study without rendering."""

    def __init__(self, color: tuple[int, int, int], n: int = 24, size: tuple[int, int] = (64, 48)):
        self.color, self.n_frames, self.size = color, n, size

    def frame(self, k: int):
        import numpy as np

        w, h = self.size
        f = np.zeros((h, w, 3), np.uint8)
        f[:] = self.color
        f[:, (3 * k) % w: (3 * k) % w + 3] = 255
        return f

    def close(self) -> None:
        pass


def build_stand_in_study(job_file: str | Path, out_dir: str | Path, platform: Mapping | None = None,
                         data_root: str | Path | None = None, study_id: str | None = None):
    """Build the (first, or `study_id`) study of a job with FlatPanel clips: the real plan, pages,
    key and tokens of that job, without running its tasks. For load tests and deployment checks."""
    from flowcore.batch import study as S
    from flowcore.batch.jobs import load_job

    job = load_job(job_file, data_root=data_root)
    st = next(s for s in job.studies if study_id is None or s.id == study_id)
    palette = [(220, 30, 30), (30, 30, 220), (30, 200, 30), (200, 160, 20), (140, 40, 160)]
    methods = sorted({job.tasks[t].method or "" for it in st.items for t in (it.a, it.b, it.source) if t})
    color = {m: palette[k % len(palette)] for k, m in enumerate(methods)}

    def panels(tid, spec, caption):
        return FlatPanel(color[job.tasks[tid].method or ""])

    return job, S.build_study(st, {}, out_dir, panels=panels,
                              platform=platform if platform is not None else S.study_platform(job, st))
