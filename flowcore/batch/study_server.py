"""`flowreel study serve`: host a study's participant folder and record every answer in SQLite.

Why Starlette + uvicorn: a small, well-kept ASGI stack (encode/, used under FastAPI) with a real
HTTP/1.1 server (h11), Range requests for the videos (FileResponse) and no framework magic to audit;
the JSON bodies are validated with pydantic, which the project already uses for job files. One
process serves a few hundred participants (benchmarks/study_load.py); TLS is left to the
researcher's reverse proxy (README), so the server listens on 127.0.0.1 by default.

What is served: files of `STUDY_DIR/participant/` only, with an extension on ALLOWED_EXT, no dot
files, no `.`/`..` segments (after percent-decoding), and whose real path (symlinks resolved) lies
inside the folder. The key, the database and anything in private/ never are. API (JSON in, JSON
out, POST only, bodies <= MAX_BODY bytes, `Content-Type: application/json`, per-address token
buckets):

- `api/hello` {study}: is this study hosted? (a set page opened without a session goes to the entry).
- `api/session` {study, params, resume}: arrive (platform URL parameters) or resume; the server
  assigns the set (study_server_db.StudyDB.arrive) and returns the session token and page.
- `api/state` {study, session}: the participant's set, status and stored answers (resume).
- `api/answer` {study, session, trial, choices: {criterion: A|B}, time_ms}: one transaction;
  idempotent per participant, trial and criterion.
- `api/finish` {study, session}: every trial answered? then attention checks (screen-out if the
  platform says so), status, and where to send the participant (study_server_platforms).
- `GET mturk-submit?session=`: the form that POSTs a finished assignment to MTurk (rendered here,
  every value escaped, because the static pages carry no form).

Nothing a participant sends is rendered into HTML: the API answers JSON; the pages are static.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import html
import json
import mimetypes
import os
import re
import secrets
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal
from urllib.parse import urlencode

from pydantic import BaseModel, ConfigDict, Field, StringConstraints, ValidationError

from flowcore.base.errors import InputError
from flowcore.batch import study as S
from flowcore.batch.study_server_db import StudyDB
from flowcore.batch.study_server_platforms import (PlatformError, StudyPlatform, frame_ancestors, outcome_target,
                                                   read_arrival)

MAX_BODY = 4096  # bytes: the largest valid request is a few hundred
ALLOWED_EXT = {".html": "text/html; charset=utf-8", ".css": "text/css; charset=utf-8",
               ".js": "text/javascript; charset=utf-8", ".mp4": "video/mp4", ".webm": "video/webm",
               ".png": "image/png", ".jpg": "image/jpeg", ".svg": "image/svg+xml"}
STUDY_CSP = S.STUDY_CSP  # the pages' own CSP, sent as a header too (with frame-ancestors)

StudyToken = Annotated[str, StringConstraints(pattern=r"^s[0-9a-z]{12}$")]
SESSION_RE = re.compile(r"^[A-Za-z0-9_-]{20,64}$")
SessionToken = Annotated[str, StringConstraints(pattern=SESSION_RE.pattern)]
TrialId = Annotated[str, StringConstraints(pattern=r"^t[0-9a-z]{12}$")]
Crit = Annotated[str, StringConstraints(pattern=r"^[a-z0-9][a-z0-9_-]{0,39}$")]
ParamName = Annotated[str, StringConstraints(pattern=r"^[A-Za-z_]{1,32}$")]
ParamValue = Annotated[str, StringConstraints(max_length=256)]


class _In(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class SessionIn(_In):
    study: StudyToken
    params: Annotated[dict[ParamName, ParamValue], Field(max_length=16)] = {}
    resume: SessionToken | None = None


class HelloIn(_In):
    study: StudyToken


class StateIn(_In):
    study: StudyToken
    session: SessionToken


class AnswerIn(StateIn):
    trial: TrialId
    choices: Annotated[dict[Crit, Literal["A", "B"]], Field(min_length=1, max_length=16)]
    time_ms: Annotated[int, Field(ge=0, le=86_400_000)] | None = None


class RateLimiter:
    """Token buckets per client address: `rate` requests per second, bursts of `burst`; at most
    `max_clients` addresses are remembered (least recently seen dropped first)."""

    def __init__(self, rate: float, burst: int, max_clients: int = 100_000):
        self.rate, self.burst, self.max_clients = float(rate), float(burst), max_clients
        self.buckets: OrderedDict[str, list[float]] = OrderedDict()

    def allow(self, addr: str, now: float | None = None) -> bool:
        if self.rate <= 0:
            return True
        now = time.monotonic() if now is None else now
        b = self.buckets.pop(addr, None) or [self.burst, now]
        b[0] = min(self.burst, b[0] + (now - b[1]) * self.rate)
        b[1] = now
        ok = b[0] >= 1.0
        if ok:
            b[0] -= 1.0
        self.buckets[addr] = b
        while len(self.buckets) > self.max_clients:
            self.buckets.popitem(last=False)
        return ok


@dataclass
class ServerConfig:
    study_dir: Path
    db_path: Path
    key_path: Path
    platform: StudyPlatform
    api_rate: float = 10.0  # requests/s per address (answers come at most a few per second)
    api_burst: int = 60
    file_rate: float = 50.0  # page, assets and clips
    file_burst: int = 300


def _inside(path: Path, root: Path) -> bool:
    try:
        return os.path.commonpath([str(path), str(root)]) == str(root)
    except ValueError:
        return False


def resolve_public(root: Path, rel: str) -> Path | None:
    """The file of the participant folder `root` that the (decoded) URL path `rel` names, or None:
    no empty, `.`, `..` or dot segments, no backslash or NUL, an allowed extension, and a real
    path inside the real `root` (so a symlink out of the folder is refused too)."""
    if rel in ("", "/"):
        rel = "index.html"
    if "\\" in rel or "\0" in rel or len(rel) > 512:
        return None
    parts = rel.split("/")
    if any(p in ("", ".", "..") or p.startswith(".") for p in parts):
        return None
    if Path(parts[-1]).suffix.lower() not in ALLOWED_EXT:
        return None
    real_root = Path(os.path.realpath(root))
    target = Path(os.path.realpath(real_root.joinpath(*parts)))
    if not _inside(target, real_root) or not target.is_file():
        return None
    return target


class StudyApp:
    """The state of one served study: key index, database, platform, rate limits."""

    def __init__(self, cfg: ServerConfig):
        self.cfg = cfg
        self.root = cfg.study_dir / "participant"
        if not (self.root / "index.html").is_file():
            raise InputError("not a study folder (no participant/index.html; build the study first)", cfg.study_dir)
        real_root = os.path.realpath(self.root)
        for what, p in (("database", cfg.db_path), ("key", cfg.key_path)):
            if _inside(Path(os.path.realpath(p)), Path(real_root)):
                raise InputError(f"the {what} must not lie inside the participant folder (it would be served)", p)
        self.key = S.load_key(cfg.key_path)
        self.token = self.key["token"]
        self.criteria = [c["id"] for c in self.key["criteria"]]
        self.att = self.key.get("attention", {}).get("criteria") or self.criteria
        self.trials, self.set_of = S.key_trials(self.key)
        self.n_sets = len(self.key["sets"])
        self.db = StudyDB(cfg.db_path, self.token)
        self.secret = self._session_secret()
        self.api_limit = RateLimiter(cfg.api_rate, cfg.api_burst)
        self.file_limit = RateLimiter(cfg.file_rate, cfg.file_burst)
        self.csp = STUDY_CSP + "; frame-ancestors " + frame_ancestors(cfg.platform)

    def _session_secret(self) -> bytes:
        """A random secret kept in the database: session tokens of identified participants are its
        HMAC of their platform id, so a returning participant gets the same token back."""
        return bytes.fromhex(self.db.meta_value("session_secret", lambda: secrets.token_hex(32)))

    def token_for(self, platform_id: str | None) -> str:
        if platform_id is None:
            return secrets.token_urlsafe(24)
        mac = hmac.new(self.secret, f"{self.cfg.platform.name}\0{platform_id}".encode(), hashlib.sha256).digest()
        return base64.urlsafe_b64encode(mac[:24]).decode().rstrip("=")

    # -- API logic (plain functions: (status, JSON) so tests and the ASGI layer share them) ----------
    def session(self, req: SessionIn) -> tuple[int, dict]:
        """Arrival: resume the browser's own session unless the URL names another participant;
        else the platform id's participant (returning) or a new one on the least-finished set."""
        if req.study != self.token:
            return 403, {"error": "unknown study"}
        try:
            arr = read_arrival(self.cfg.platform, req.params)
        except PlatformError as exc:
            return 400, {"error": str(exc)}
        if req.resume:
            p = self.db.by_session(req.resume)
            if p is not None and (arr.platform_id is None or arr.platform_id == p.platform_id):
                return 200, self._state(p, req.resume)
        if arr.preview:
            return 200, {"preview": True, "platform": self.cfg.platform.name}
        tok = self.token_for(arr.platform_id)
        p, _ = self.db.arrive(self.cfg.platform.name, arr.platform_id, arr.params, self.n_sets, tok)
        return 200, self._state(p, tok)

    def hello(self, req: HelloIn) -> tuple[int, dict]:
        """Tells a set page opened without a session that the study is hosted (go to the entry page)."""
        return (200, {"hosted": True}) if req.study == self.token else (403, {"error": "unknown study"})

    def _state(self, p, tok: str) -> dict:
        out = {"session": tok, "set": p.set_no, "page": f"set-{p.set_no}.html", "status": p.status,
               "platform": self.cfg.platform.name, "participant": p.platform_id or "",
               "answers": self.db.answers_of(p.id)}
        if p.status != "active":
            target = outcome_target(self.cfg.platform, p.status, p.platform_id, p.params)
            if target.pop("mturk", None) is not None:
                # MTurk wants a form POSTed from the frame: the server renders it (mturk_page).
                target["redirect"] = "mturk-submit?" + urlencode({"session": tok})
            out["outcome"] = target
        return out

    def mturk_page(self, session: str) -> tuple[int, str]:
        """The HTML form that submits a finished MTurk assignment (every value escaped)."""
        p = self.db.by_session(session) if SESSION_RE.match(session or "") else None
        if p is None or p.status == "active" or self.cfg.platform.name != "mturk":
            return 404, "<!doctype html><title>not found</title><p>not found</p>"
        t = outcome_target(self.cfg.platform, p.status, p.platform_id, p.params)["mturk"]
        e = html.escape
        fields = "".join(f'<input type="hidden" name="{e(k)}" value="{e(v)}">'
                         for k, v in (("assignmentId", t["assignmentId"]), ("outcome", t["outcome"]))
                         if v is not None)
        return 200, ('<!doctype html><html lang="en"><head><meta charset="utf-8"><title>Submit</title></head>'
                     f'<body><form action="{e(t["action"])}" method="post">{fields}'
                     '<p>Your answers have been saved.</p><button type="submit">Submit the HIT</button>'
                     '</form></body></html>')

    def _participant(self, req: StateIn):
        if req.study != self.token:
            return None, (403, {"error": "unknown study"})
        p = self.db.by_session(req.session)
        if p is None:
            return None, (401, {"error": "unknown session"})
        return p, None

    def state(self, req: StateIn) -> tuple[int, dict]:
        p, err = self._participant(req)
        return err if err else (200, self._state(p, req.session))

    def answer(self, req: AnswerIn) -> tuple[int, dict]:
        p, err = self._participant(req)
        if err:
            return err
        if self.set_of.get(req.trial) != p.set_no:
            return 403, {"error": "unknown trial"}
        bad = [c for c in req.choices if c not in self.criteria]
        if bad:
            return 422, {"error": "unknown criterion"}
        try:
            new, changed = self.db.record(p.id, req.trial, req.choices, req.time_ms)
        except PermissionError:
            return 409, {"error": "finished", "status": "finished"}
        return 200, {"ok": True, "stored": new, "changed": changed}

    def finish(self, req: StateIn) -> tuple[int, dict]:
        p, err = self._participant(req)
        if err:
            return err
        if p.status == "active":
            answers = self.db.answers_of(p.id)
            set_trials = [t for t in self.key["sets"][p.set_no - 1]["trials"]]
            missing = sum(1 for t in set_trials for c in self.criteria if c not in answers.get(t["trial"], {}))
            if missing:
                return 409, {"error": "unanswered", "missing": missing}
            checks = S.attention_results(set_trials, self.trials, answers, self.att)
            reasons = [why for _, ok, why in checks if not ok]
            status = "screened_out" if reasons and self.cfg.platform.attention_fail == "screen_out" else "completed"
            self.db.finish(p.id, status, reasons)
            p = self.db.by_session(req.session)
        return 200, self._state(p, req.session)


def _json(status: int, body: dict, extra: dict | None = None):
    from starlette.responses import Response

    return Response(json.dumps(body, ensure_ascii=True), status_code=status, media_type="application/json",
                    headers={"Cache-Control": "no-store", **(extra or {})})


async def _read_body(request) -> bytes | None:
    """The request body, or None when longer than MAX_BODY (read no further)."""
    cl = request.headers.get("content-length")
    if cl is not None and (not cl.isdigit() or int(cl) > MAX_BODY):
        return None
    buf = bytearray()
    async for chunk in request.stream():
        buf += chunk
        if len(buf) > MAX_BODY:
            return None
    return bytes(buf)


def create_app(cfg: ServerConfig):
    """The ASGI app (Starlette) of one study."""
    from starlette.applications import Starlette
    from starlette.concurrency import run_in_threadpool
    from starlette.responses import FileResponse, HTMLResponse, PlainTextResponse, Response
    from starlette.routing import Route

    state = StudyApp(cfg)
    models = {"hello": HelloIn, "session": SessionIn, "state": StateIn, "answer": AnswerIn, "finish": StateIn}
    handlers = {"hello": state.hello, "session": state.session, "state": state.state, "answer": state.answer,
                "finish": state.finish}

    def headers() -> dict:
        return {"Content-Security-Policy": state.csp, "X-Content-Type-Options": "nosniff",
                "Referrer-Policy": "no-referrer", "Cross-Origin-Resource-Policy": "same-origin",
                "Cross-Origin-Opener-Policy": "same-origin"}

    async def api(request):
        name = request.path_params["name"]
        addr = request.client.host if request.client else "-"
        if name not in models:
            return _json(404, {"error": "not found"}, headers())
        if not state.api_limit.allow(addr):
            return _json(429, {"error": "too many requests"}, {**headers(), "Retry-After": "2"})
        ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if ctype != "application/json":
            return _json(415, {"error": "expected application/json"}, headers())
        body = await _read_body(request)
        if body is None:
            return _json(413, {"error": f"request body over {MAX_BODY} bytes"}, headers())
        try:
            req = models[name].model_validate_json(body)
        except ValidationError as exc:
            # Name the fields only: never echo what was sent.
            fields = sorted({".".join(map(str, e["loc"])) or "body" for e in exc.errors()})
            return _json(422, {"error": "invalid request", "fields": fields[:8]}, headers())
        code, out = await run_in_threadpool(handlers[name], req)
        return _json(code, out, headers())

    async def files(request):
        addr = request.client.host if request.client else "-"
        if not state.file_limit.allow(addr):
            return PlainTextResponse("too many requests", 429, headers={**headers(), "Retry-After": "2"})
        path = resolve_public(state.root, request.path_params.get("path", ""))
        if path is None:
            return PlainTextResponse("not found", 404, headers=headers())
        media = ALLOWED_EXT.get(path.suffix.lower()) or mimetypes.guess_type(path.name)[0] or "application/octet-stream"
        h = headers()
        h["Cache-Control"] = "no-cache" if path.suffix == ".html" else "public, max-age=3600"
        return FileResponse(path, media_type=media, headers=h)

    async def mturk(request):
        addr = request.client.host if request.client else "-"
        if not state.api_limit.allow(addr):
            return PlainTextResponse("too many requests", 429, headers={**headers(), "Retry-After": "2"})
        code, page = await run_in_threadpool(state.mturk_page, request.query_params.get("session", ""))
        return HTMLResponse(page, code, headers={**headers(), "Cache-Control": "no-store"})

    async def favicon(request):  # browsers ask for it; the pages have none
        return Response(b"", 204, headers=headers())

    async def not_allowed(request):
        return PlainTextResponse("method not allowed", 405, headers=headers())

    routes = [Route("/api/{name}", api, methods=["POST"]),
              Route("/api/{name}", not_allowed, methods=["GET", "PUT", "DELETE", "PATCH"]),
              Route("/mturk-submit", mturk, methods=["GET"]),
              Route("/favicon.ico", favicon, methods=["GET", "HEAD"]),
              Route("/", files, methods=["GET", "HEAD"]),
              Route("/{path:path}", files, methods=["GET", "HEAD"])]
    app = Starlette(routes=routes)
    app.state.study = state
    return app


def serve(cfg: ServerConfig, host: str = "127.0.0.1", port: int = 8000, access_log: bool = False,
          trusted_proxies: str = "127.0.0.1") -> None:
    """Run the server until interrupted (uvicorn; X-Forwarded-For trusted from `trusted_proxies`)."""
    import uvicorn

    app = create_app(cfg)
    st = app.state.study
    print(f"flowreel study serve: study {st.key['study']} ({st.n_sets} set(s), platform {cfg.platform.name}) "
          f"at http://{host}:{port}/ ; answers -> {cfg.db_path}", flush=True)
    uvicorn.run(app, host=host, port=port, log_level="warning", access_log=access_log, proxy_headers=True,
                forwarded_allow_ips=trusted_proxies, server_header=False, date_header=True,
                limit_concurrency=2000, timeout_keep_alive=30, h11_max_incomplete_event_size=16 * 1024)
