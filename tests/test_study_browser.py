"""A participant in real headless Debian Chromium against the real `flowreel study serve`: arrives
from a Prolific link, is assigned a set, answers with real mouse clicks (a double click among
them), goes Back to change an answer, reloads mid-set and resumes, loses the server (kill -9)
mid-set and the unsaved answer is sent once it is back, finishes, and is shown the completion code
and link; the database then holds exactly the answers clicked, once each, the changed one revised."""

from __future__ import annotations

import json
import time

import pytest

from devkit.browser import find_chromium
from devkit.devtools import Chromium
from test_study_server import PROLIFIC, Server, chooser, rows, study  # noqa: F401 (fixture)

pytestmark = [pytest.mark.browser,
              pytest.mark.skipif(find_chromium() is None, reason="Debian chromium is not installed")]

JS_STATE = "JSON.stringify({p: document.getElementById('progress').textContent, " \
           "s: document.getElementById('save-status').textContent})"


def _click(page, css: str) -> None:
    """A real left click (trusted mouse events through the DevTools input domain) at the centre of
    the element `css`, scrolled into view first: what a participant's mouse does. The point is
    taken once the element is what the page shows there (videos still sizing themselves move the
    layout), as a person aims at what they see."""
    probe = f"""(() => {{ const e = document.querySelector({json.dumps(css)});
        e.scrollIntoView({{block: 'center'}}); const r = e.getBoundingClientRect();
        const x = r.left + r.width / 2, y = r.top + r.height / 2, at = document.elementFromPoint(x, y);
        return (at === e || (at && at.contains(e)) || (e.contains && e.contains(at))) ? [x, y] : null; }})()"""
    end = time.monotonic() + 15
    while (xy := page.evaluate(probe)) is None:
        assert time.monotonic() < end, f"{css} is not clickable"
        time.sleep(0.05)
    x, y = xy
    page.send("Input.dispatchMouseEvent", {"type": "mouseMoved", "x": x, "y": y})
    for kind in ("mousePressed", "mouseReleased"):
        page.send("Input.dispatchMouseEvent", {"type": kind, "x": x, "y": y, "button": "left", "clickCount": 1})


def _choose(page, criterion: str, choice: str) -> None:
    css = f'#questions fieldset[data-criterion="{criterion}"] input[value="{choice}"]'
    _click(page, css)
    _wait(page, f"document.querySelector({json.dumps(css)}).checked", timeout_s=5)


def _pair_shown(page, k: int, n: int) -> None:
    """Pair k (0-based) of n is on screen and its clips' sizes are known (metadata loaded), so the
    questions stay where they are drawn."""
    _wait(page, f"document.getElementById('progress').textContent === 'Pair {k + 1} of {n}'")
    _wait(page, "document.getElementById('pair-video').readyState >= 1 && (document.getElementById('source-box')"
                ".classList.contains('hidden') || document.getElementById('source-video').readyState >= 1)")


def _answer_current(page, choose, set_no: int, trials: list[dict], k: int, criteria: list[str]) -> dict:
    """Click this pair's answers (as `choose` says) and return them; the first one is clicked twice
    (a double click must not store anything twice)."""
    _pair_shown(page, k, len(trials))
    tid = trials[k]["id"]
    choices = {c: choose(set_no, tid, c) for c in criteria}
    for j, c in enumerate(criteria):
        for _ in range(2 if j == 0 else 1):
            _choose(page, c, choices[c])
    checked = page.evaluate("JSON.stringify(Array.from(document.querySelectorAll('#questions input:checked'))"
                            ".map(r => [r.name.slice(2), r.value]))")
    assert sorted(map(tuple, json.loads(checked))) == sorted(choices.items())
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


def _saved(page, timeout_s: float = 30.0) -> None:
    _wait(page, "document.getElementById('save-status').textContent === 'Saved'", timeout_s)


def test_participant_completes_a_set_in_chromium_with_reload_and_lost_server(study, tmp_path):
    sdir, key = study
    srv = Server(sdir, tmp_path / "browser.sqlite", extra=())  # the default rate limits
    criteria = [c["id"] for c in key["criteria"]]
    choose = chooser(key)
    clicked: dict[str, dict] = {}
    shots = tmp_path / "shots"  # for a person to look at (pytest --basetemp=DIR keeps them)
    shots.mkdir()
    try:
        with Chromium(timeout_s=60) as browser:
            page = browser.open("about:blank")
            page.send("Emulation.setDeviceMetricsOverride", {"width": 1280, "height": 900, "deviceScaleFactor": 1,
                                                             "mobile": False})
            page.navigate(f"http://127.0.0.1:{srv.port}/?PROLIFIC_PID=chrome1&STUDY_ID=st&SESSION_ID=se")
            _wait(page, "/set-\\d+\\.html$/.test(location.pathname) && location.hash.startsWith('#session=') "
                        "&& !document.getElementById('start').disabled")
            assert page.evaluate("document.getElementById('pid-row').classList.contains('hidden')") is True
            data = json.loads(page.evaluate("document.getElementById('survey-data').textContent"))
            set_no, trials = data["set"], data["trials"]
            assert [t["id"] for t in trials] == [t["trial"] for t in key["sets"][set_no - 1]["trials"]]
            n, half = len(trials), len(trials) // 2
            _click(page, '#start')
            for k in range(half):
                clicked[trials[k]["id"]] = _answer_current(page, choose, set_no, trials, k, criteria)
                _saved(page)
                if k == 0:
                    page.screenshot(shots / "1-pair-saved.png", 1280, 900)
                _click(page, '#next')
            # Back to the last pair, change one answer: the stored answer is updated, not added
            _pair_shown(page, half, n)
            _click(page, '#back')
            _pair_shown(page, half - 1, n)
            changed = (trials[half - 1]["id"], criteria[0])
            new = "A" if clicked[changed[0]][changed[1]] == "B" else "B"
            _choose(page, criteria[0], new)
            clicked[changed[0]][changed[1]] = new
            _saved(page)
            _click(page, '#next')
            _wait(page, f"document.getElementById('progress').textContent === 'Pair {half + 1} of {n}'")
            # reload mid-set: the server's copy brings the participant back to the next pair
            page.evaluate("location.reload()")
            time.sleep(0.5)
            _wait(page, "document.getElementById('start').textContent === 'Continue' "
                        "&& !document.getElementById('start').disabled")
            assert "Welcome back" in page.evaluate("document.getElementById('online-note').textContent")
            _click(page, '#start')
            _wait(page, f"document.getElementById('progress').textContent === 'Pair {half + 1} of {n}'")
            # the server dies (kill -9) while the participant answers: the answer waits and is sent later
            srv.kill9()
            clicked[trials[half]["id"]] = _answer_current(page, choose, set_no, trials, half, criteria)
            _wait(page, "document.getElementById('save-status').textContent.startsWith('Not saved yet')")
            page.screenshot(shots / "2-not-saved-yet.png", 1280, 900)
            srv.restart()
            _saved(page, 60.0)  # the page retries every few seconds (at most 10 s apart)
            _click(page, '#next')
            for k in range(half + 1, n):
                clicked[trials[k]["id"]] = _answer_current(page, choose, set_no, trials, k, criteria)
                _saved(page)
                _click(page, '#next')
            _wait(page, "!document.getElementById('done-online').classList.contains('hidden')")
            page.screenshot(shots / "3-done.png", 1280, 900)
            code = page.evaluate("document.getElementById('done-code').textContent")
            href = page.evaluate("document.getElementById('done-link').getAttribute('href')")
            message = page.evaluate("document.getElementById('done-message').textContent")
            link_text = page.evaluate("document.getElementById('done-link').textContent")
            # the server lost during the outage shows as failed requests; nothing else may go wrong
            errors = [e for e in page.errors if "ERR_CONNECTION_REFUSED" not in e]
            assert errors == [], errors
    finally:
        srv.stop()
    assert code == PROLIFIC["completion_code"]
    assert href == f"https://app.prolific.com/submissions/complete?cc={PROLIFIC['completion_code']}"
    assert message == "Your answers have been saved."
    assert link_text == "Return to Prolific to complete your submission"
    (status,), = rows(srv.db, "SELECT status FROM participants WHERE platform_id = 'chrome1'")
    assert status == "completed"
    stored = rows(srv.db, "SELECT a.trial, a.criterion, a.choice FROM answers a JOIN participants p "
                          "ON p.id = a.participant WHERE p.platform_id = 'chrome1'")
    assert sorted(stored) == sorted((t, c, ch) for t, a in clicked.items() for c, ch in a.items())
    assert len(clicked) == len(key["sets"][set_no - 1]["trials"])
    revised = rows(srv.db, "SELECT a.trial, a.criterion FROM answers a JOIN participants p ON p.id = a.participant "
                           "WHERE p.platform_id = 'chrome1' AND a.revisions > 0")
    assert revised == [changed]
