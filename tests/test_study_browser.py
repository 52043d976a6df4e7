"""A participant in real headless Debian Chromium against the real `flowreel study serve`: arrives
from a Prolific link, is assigned a set, answers by clicking, reloads mid-set and resumes, loses
the server (kill -9) mid-set and the unsaved answer is sent once it is back, finishes, and is shown
the completion code and link; the database then holds exactly the answers clicked."""

from __future__ import annotations

import json
import time

import pytest

from devkit.browser import find_chromium
from devkit.devtools import Chromium
from flowcore.batch import study as S
from test_study_server import PROLIFIC, Server, chooser, rows, study  # noqa: F401 (fixture)

pytestmark = [pytest.mark.browser,
              pytest.mark.skipif(find_chromium() is None, reason="Debian chromium is not installed")]

JS_STATE = "JSON.stringify({p: document.getElementById('progress').textContent, " \
           "s: document.getElementById('save-status').textContent})"


def _answer_current(page, choose, set_no: int, trials: list[dict], k: int, criteria: list[str]) -> dict:
    """Click this pair's answers (as `choose` says) and return them."""
    n = len(trials)
    _wait(page, f"document.getElementById('progress').textContent === 'Pair {k + 1} of {n}'")
    tid = trials[k]["id"]
    choices = {c: choose(set_no, tid, c) for c in criteria}
    page.evaluate(f"""(() => {{ const ch = {json.dumps(choices)};
        for (const fs of document.querySelectorAll('#questions fieldset'))
            fs.querySelector('input[value="' + ch[fs.dataset.criterion] + '"]').click(); }})()""")
    return choices


def _wait(page, expr: str, timeout_s: float = 30.0):
    """page.wait_for that tolerates the page navigating or reloading under it."""
    from devkit.browser import BrowserError

    end = time.monotonic() + timeout_s
    while True:
        try:
            return page.wait_for(f"(() => {{ try {{ return {expr}; }} catch (e) {{ return false; }} }})()",
                                 timeout_s=max(0.1, end - time.monotonic()))
        except BrowserError:
            if time.monotonic() > end:
                raise
            time.sleep(0.1)


def _saved(page) -> None:
    _wait(page, "document.getElementById('save-status').textContent === 'Saved'")


def test_participant_completes_a_set_in_chromium_with_reload_and_lost_server(study, tmp_path):
    sdir, key = study
    srv = Server(sdir, tmp_path / "browser.sqlite", extra=())  # the default rate limits
    criteria = [c["id"] for c in key["criteria"]]
    choose = chooser(key)
    clicked: dict[str, dict] = {}
    try:
        with Chromium(timeout_s=60) as browser:
            page = browser.open("about:blank")
            page.navigate(f"http://127.0.0.1:{srv.port}/?PROLIFIC_PID=chrome1&STUDY_ID=st&SESSION_ID=se")
            _wait(page, "/set-\\d+\\.html$/.test(location.pathname) && location.hash.startsWith('#session=') "
                        "&& !document.getElementById('start').disabled")
            assert page.evaluate("document.getElementById('pid-row').classList.contains('hidden')") is True
            data = json.loads(page.evaluate("document.getElementById('survey-data').textContent"))
            set_no, trials = data["set"], data["trials"]
            assert [t["id"] for t in trials] == [t["trial"] for t in key["sets"][set_no - 1]["trials"]]
            n, half = len(trials), len(trials) // 2
            page.evaluate("document.getElementById('start').click()")
            for k in range(half):
                clicked[trials[k]["id"]] = _answer_current(page, choose, set_no, trials, k, criteria)
                _saved(page)
                page.evaluate("document.getElementById('next').click()")
            # reload mid-set: the server's copy brings the participant back to the next pair
            page.evaluate("location.reload()")
            time.sleep(0.5)
            _wait(page, "document.getElementById('start').textContent === 'Continue' "
                        "&& !document.getElementById('start').disabled")
            assert "Welcome back" in page.evaluate("document.getElementById('online-note').textContent")
            page.evaluate("document.getElementById('start').click()")
            _wait(page, f"document.getElementById('progress').textContent === 'Pair {half + 1} of {n}'")
            # the server dies (kill -9) while the participant answers: the answer waits and is sent later
            srv.kill9()
            clicked[trials[half]["id"]] = _answer_current(page, choose, set_no, trials, half, criteria)
            _wait(page, "document.getElementById('save-status').textContent.startsWith('Not saved yet')")
            srv.restart()
            _saved(page)
            page.evaluate("document.getElementById('next').click()")
            for k in range(half + 1, n):
                clicked[trials[k]["id"]] = _answer_current(page, choose, set_no, trials, k, criteria)
                _saved(page)
                page.evaluate("document.getElementById('next').click()")
            _wait(page, "!document.getElementById('done-online').classList.contains('hidden')")
            code = page.evaluate("document.getElementById('done-code').textContent")
            href = page.evaluate("document.getElementById('done-link').getAttribute('href')")
            message = page.evaluate("document.getElementById('done-message').textContent")
            # the server lost during the outage shows as failed requests; nothing else may go wrong
            errors = [e for e in page.errors if "ERR_CONNECTION_REFUSED" not in e]
            assert errors == [], errors
    finally:
        srv.stop()
    assert code == PROLIFIC["completion_code"]
    assert href == f"https://app.prolific.com/submissions/complete?cc={PROLIFIC['completion_code']}"
    assert message == "Your answers have been saved."
    (status,), = rows(srv.db, "SELECT status FROM participants WHERE platform_id = 'chrome1'")
    assert status == "completed"
    stored = rows(srv.db, "SELECT a.trial, a.criterion, a.choice FROM answers a JOIN participants p "
                          "ON p.id = a.participant WHERE p.platform_id = 'chrome1'")
    assert sorted(stored) == sorted((t, c, ch) for t, a in clicked.items() for c, ch in a.items())
    assert len(clicked) == len(key["sets"][set_no - 1]["trials"])
