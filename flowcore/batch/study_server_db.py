"""The answers database of a hosted study (SQLite, one file, kept beside the key in private/).

Why SQLite: one researcher, one server process, a few hundred participants: a single file that
Python reads without a database server, that R/pandas can open, and whose WAL journal makes every
committed answer survive a crash of the server (tested with kill -9). Each answer is one
`BEGIN IMMEDIATE ... COMMIT` transaction with `synchronous=FULL`; the server acknowledges it only
after the commit returns.

Schema (PRAGMA user_version = SCHEMA_VERSION; `meta` names the study token so a database of
another study is refused):

- participants(id, session_hash, platform, platform_id, params JSON, set_no, status, reasons JSON,
  created, last_seen, finished): status is active | completed | screened_out; times are Unix
  seconds (UTC). Only the SHA-256 of the session token is stored. (platform, platform_id) is
  unique, so a returning participant gets the same row (and set) back.
- answers(participant, trial, criterion, choice, time_ms, first_at, updated_at, revisions):
  primary key (participant, trial, criterion): a retry or a double click updates in place and can
  never add a row; `revisions` counts changed choices (a participant going Back to change an answer).
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Mapping, Sequence

from flowcore.base.errors import InputError

SCHEMA_VERSION = 1
ACTIVE_WINDOW_S = 3600.0  # an unfinished participant counts towards its set's balance for an hour
FINAL = ("completed", "screened_out")

_SCHEMA = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE participants (
  id INTEGER PRIMARY KEY,
  session_hash TEXT NOT NULL UNIQUE,
  platform TEXT NOT NULL,
  platform_id TEXT,
  params TEXT NOT NULL,
  set_no INTEGER NOT NULL,
  status TEXT NOT NULL DEFAULT 'active' CHECK (status IN ('active', 'completed', 'screened_out')),
  reasons TEXT NOT NULL DEFAULT '[]',
  created REAL NOT NULL,
  last_seen REAL NOT NULL,
  finished REAL,
  UNIQUE (platform, platform_id)
);
CREATE TABLE answers (
  participant INTEGER NOT NULL REFERENCES participants(id),
  trial TEXT NOT NULL,
  criterion TEXT NOT NULL,
  choice TEXT NOT NULL CHECK (choice IN ('A', 'B')),
  time_ms INTEGER,
  first_at REAL NOT NULL,
  updated_at REAL NOT NULL,
  revisions INTEGER NOT NULL DEFAULT 0,
  PRIMARY KEY (participant, trial, criterion)
) WITHOUT ROWID;
"""


def session_hash(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


@dataclass
class Participant:
    id: int
    platform: str
    platform_id: str | None
    params: dict
    set_no: int
    status: str
    reasons: list
    created: float
    last_seen: float
    finished: float | None

    @property
    def label(self) -> str:
        """The id the analysis shows: the platform's id, else anon-<row>."""
        return self.platform_id or f"anon-{self.id}"


def _participant(row: Sequence) -> Participant:
    return Participant(row[0], row[1], row[2], json.loads(row[3]), row[4], row[5], json.loads(row[6]),
                       row[7], row[8], row[9])


_COLS = "id, platform, platform_id, params, set_no, status, reasons, created, last_seen, finished"


def _connect(path: Path) -> sqlite3.Connection:
    con = sqlite3.connect(str(path), timeout=30.0, isolation_level=None, check_same_thread=False)
    con.execute("PRAGMA journal_mode=WAL")
    con.execute("PRAGMA synchronous=FULL")
    con.execute("PRAGMA foreign_keys=ON")
    return con


class StudyDB:
    """The database of one study (thread-safe: one connection behind a lock; the server calls it
    from a thread pool). `study_token` is the key's token; a database of another study is refused."""

    def __init__(self, path: str | Path, study_token: str, create: bool = True):
        self.path = Path(path)
        if not create and not self.path.is_file():
            raise InputError("no such study database", self.path)
        self.lock = threading.Lock()
        try:
            self.con = _connect(self.path)
            self._init(study_token, create)
        except sqlite3.DatabaseError as exc:
            raise InputError(f"not a study database: {exc}", self.path) from None

    def _init(self, token: str, create: bool) -> None:
        ver = self.con.execute("PRAGMA user_version").fetchone()[0]
        if ver == 0:
            if not create:
                raise InputError("not a flowreel study database (no schema)", self.path)
            self.con.execute("BEGIN IMMEDIATE")
            try:
                for stmt in _SCHEMA.split(";"):
                    if stmt.strip():
                        self.con.execute(stmt)
                self.con.execute("INSERT INTO meta VALUES ('study', ?), ('created', ?)", (token, str(time.time())))
                self.con.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
                self.con.execute("COMMIT")
            except BaseException:
                self.con.execute("ROLLBACK")
                raise
        elif ver > SCHEMA_VERSION:
            raise InputError(f"study database schema {ver} is newer than this flowreel ({SCHEMA_VERSION})", self.path)
        got = self.con.execute("SELECT value FROM meta WHERE key = 'study'").fetchone()
        if got is None or got[0] != token:
            raise InputError(f"the database belongs to another study (token {got and got[0]!r}, key has {token!r})",
                             self.path)

    def close(self) -> None:
        with self.lock:
            self.con.close()

    # -- transactions ------------------------------------------------------------------------------
    def _tx(self):
        db = self

        class _Tx:
            def __enter__(self):
                db.lock.acquire()
                db.con.execute("BEGIN IMMEDIATE")
                return db.con

            def __exit__(self, et, ev, tb):
                try:
                    db.con.execute("ROLLBACK" if et else "COMMIT")
                finally:
                    db.lock.release()
                return False

        return _Tx()

    def arrive(self, platform: str, platform_id: str | None, params: Mapping[str, str], n_sets: int,
               token: str, now: float | None = None) -> tuple[Participant, bool]:
        """The participant with this platform id (returning: same row), else a new one on the set
        with the fewest finished participants (ties: fewest active in the last hour, then lowest
        set). `token` is the new session token (only its hash is stored). Returns (row, is_new)."""
        now = time.time() if now is None else now
        with self._tx() as con:
            if platform_id is not None:
                row = con.execute(f"SELECT {_COLS} FROM participants WHERE platform = ? AND platform_id = ?",
                                  (platform, platform_id)).fetchone()
                if row is not None:
                    return _participant(row), False
            counts = {s: [0, 0] for s in range(1, n_sets + 1)}
            for s, fin, act in con.execute(
                    "SELECT set_no, SUM(status != 'active'), SUM(status = 'active' AND last_seen > ?) "
                    "FROM participants GROUP BY set_no", (now - ACTIVE_WINDOW_S,)):
                if s in counts:
                    counts[s] = [fin or 0, act or 0]
            set_no = min(counts, key=lambda s: (counts[s][0], counts[s][1], s))
            cur = con.execute("INSERT INTO participants (session_hash, platform, platform_id, params, set_no, "
                              "created, last_seen) VALUES (?, ?, ?, ?, ?, ?, ?)",
                              (session_hash(token), platform, platform_id, json.dumps(dict(params)), set_no, now, now))
            row = con.execute(f"SELECT {_COLS} FROM participants WHERE id = ?", (cur.lastrowid,)).fetchone()
            return _participant(row), True

    def meta_value(self, key: str, default: Callable[[], str]) -> str:
        """The `meta` value of `key`, stored as default() the first time (one transaction)."""
        with self._tx() as con:
            row = con.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
            if row is None:
                row = (default(),)
                con.execute("INSERT INTO meta VALUES (?, ?)", (key, row[0]))
        return row[0]

    def by_session(self, token: str) -> Participant | None:
        with self.lock:
            row = self.con.execute(f"SELECT {_COLS} FROM participants WHERE session_hash = ?",
                                   (session_hash(token),)).fetchone()
        return None if row is None else _participant(row)

    def record(self, participant: int, trial: str, choices: Mapping[str, str], time_ms: int | None,
               now: float | None = None) -> tuple[int, int]:
        """Store the answers of one trial in one transaction: (new rows, changed rows). A repeat of
        the same choice changes nothing; an answer to a finished participant is refused."""
        now = time.time() if now is None else now
        new = changed = 0
        with self._tx() as con:
            st = con.execute("SELECT status FROM participants WHERE id = ?", (participant,)).fetchone()
            if st is None or st[0] != "active":
                raise PermissionError("this participant has finished")
            for crit, choice in choices.items():
                old = con.execute("SELECT choice FROM answers WHERE participant = ? AND trial = ? AND criterion = ?",
                                  (participant, trial, crit)).fetchone()
                if old is None:
                    con.execute("INSERT INTO answers VALUES (?, ?, ?, ?, ?, ?, ?, 0)",
                                (participant, trial, crit, choice, time_ms, now, now))
                    new += 1
                elif old[0] != choice:
                    con.execute("UPDATE answers SET choice = ?, time_ms = ?, updated_at = ?, revisions = revisions + 1 "
                                "WHERE participant = ? AND trial = ? AND criterion = ?",
                                (choice, time_ms, now, participant, trial, crit))
                    changed += 1
            con.execute("UPDATE participants SET last_seen = ? WHERE id = ?", (now, participant))
        return new, changed

    def answers_of(self, participant: int) -> dict[str, dict[str, str]]:
        with self.lock:
            rows = self.con.execute("SELECT trial, criterion, choice FROM answers WHERE participant = ?",
                                    (participant,)).fetchall()
        out: dict[str, dict[str, str]] = {}
        for t, c, ch in rows:
            out.setdefault(t, {})[c] = ch
        return out

    def finish(self, participant: int, status: str, reasons: Iterable[str], now: float | None = None) -> None:
        """Mark a participant completed or screened_out (once: a second finish keeps the first)."""
        assert status in FINAL
        now = time.time() if now is None else now
        with self._tx() as con:
            con.execute("UPDATE participants SET status = ?, reasons = ?, finished = ?, last_seen = ? "
                        "WHERE id = ? AND status = 'active'", (status, json.dumps(list(reasons)), now, now, participant))

    # -- reading (analysis, benchmark) -------------------------------------------------------------
    def participants(self) -> list[Participant]:
        with self.lock:
            rows = self.con.execute(f"SELECT {_COLS} FROM participants ORDER BY id").fetchall()
        return [_participant(r) for r in rows]

    def all_answers(self) -> list[tuple]:
        """(participant, trial, criterion, choice, time_ms, first_at, updated_at, revisions) rows."""
        with self.lock:
            return self.con.execute("SELECT * FROM answers ORDER BY participant, first_at").fetchall()


def open_readonly(path: str | Path, study_token: str) -> StudyDB:
    """Open an existing database for analysis (refused when missing or of another study)."""
    return StudyDB(path, study_token, create=False)
