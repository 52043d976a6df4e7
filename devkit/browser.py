"""Headless Chromium helpers for tests and pages: dump a page's DOM after its scripts ran, and
check that a video actually plays in the browser (readyState >= 2 and advancing currentTime).

Uses Debian's `chromium` (or $FLOWREEL_CHROMIUM) with the flags that work without a display,
GPU, network or sandbox; every run gets a fresh empty profile directory. Virtual time
(`--virtual-time-budget`) lets page timers and media playback run ahead of the wall clock.
"""

from __future__ import annotations

import html
import json
import os
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Sequence

CHROMIUM_FLAGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-default-apps",
    "--mute-audio", "--autoplay-policy=no-user-gesture-required",
)
RESULT_MARKER = "FLOWREEL_RESULT:"


class BrowserError(RuntimeError):
    """Chromium missing, crashed or timed out; the message says which."""


def find_chromium() -> str | None:
    """Path of a Chromium binary: $FLOWREEL_CHROMIUM, else chromium / chromium-browser / google-chrome."""
    env = os.environ.get("FLOWREEL_CHROMIUM")
    if env:
        return env if Path(env).exists() or shutil.which(env) else None
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        p = shutil.which(name)
        if p:
            return p
    return None


def dump_dom(target: str | Path, virtual_time_budget_ms: int = 5000, timeout_s: float = 90.0,
             extra_args: Sequence[str] = ()) -> str:
    """Load `target` (a file path or URL) headlessly and return the DOM after scripts ran."""
    exe = find_chromium()
    if exe is None:
        raise BrowserError("chromium not found: install the Debian package `chromium` (or set FLOWREEL_CHROMIUM)")
    url = str(target)
    if "://" not in url:
        url = Path(url).resolve().as_uri()
    profile = tempfile.mkdtemp(prefix="flowreel-chromium-")
    try:
        cmd = [exe, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", "--dump-dom",
               f"--virtual-time-budget={int(virtual_time_budget_ms)}", *extra_args, url]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
        except subprocess.TimeoutExpired as exc:
            raise BrowserError(f"chromium timed out after {timeout_s:.0f} s loading {url}") from exc
        if proc.returncode != 0 and not proc.stdout:
            raise BrowserError(f"chromium exited {proc.returncode}: {proc.stderr.strip()[-500:]}")
        return proc.stdout
    finally:
        shutil.rmtree(profile, ignore_errors=True)


def extract_result(dom: str, marker: str = RESULT_MARKER) -> dict | None:
    """The JSON a page wrote after `marker` (e.g. into a <pre>), or None."""
    i = dom.find(marker)
    if i < 0:
        return None
    text = html.unescape(dom[i + len(marker):])
    end = text.find("<")
    if end >= 0:
        text = text[:end]
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return None


_PROBE_PAGE = """<!doctype html>
<html><head><meta charset="utf-8"><title>flowreel video probe</title></head>
<body><video id="v" src="{src}" muted autoplay playsinline preload="auto"></video>
<pre id="result">pending</pre>
<script>
const v = document.getElementById("v");
const times = [];
let playError = null;
v.play().catch(e => {{ playError = String(e); }});
function done() {{
  document.getElementById("result").textContent = "{marker_a}" + "{marker_b}" + JSON.stringify({{
    readyState: v.readyState, duration: v.duration, videoWidth: v.videoWidth, videoHeight: v.videoHeight,
    error: v.error ? v.error.code : null, playError, paused: v.paused, times}});
}}
let n = 0;
const timer = setInterval(() => {{
  times.push(v.currentTime);
  if (++n >= {samples} || v.error) {{ clearInterval(timer); done(); }}
}}, {interval});
</script></body></html>
"""


def probe_video_playback(video: str | Path, samples: int = 10, interval_ms: int = 200,
                         timeout_s: float = 90.0) -> dict:
    """Play `video` in headless Chromium and report readyState, duration, size, decode error and
    currentTime samples; `plays` is True when readyState >= 2 and currentTime advanced."""
    video = Path(video).resolve()
    if not video.is_file():
        raise BrowserError(f"{video}: no such video")
    with tempfile.TemporaryDirectory(prefix="flowreel-probe-") as d:
        page = Path(d) / "probe.html"
        page.write_text(_PROBE_PAGE.format(src=html.escape(video.as_uri(), quote=True), marker_a=RESULT_MARKER[:4],
                                           marker_b=RESULT_MARKER[4:],
                                           samples=int(samples), interval=int(interval_ms)))
        dom = dump_dom(page, virtual_time_budget_ms=samples * interval_ms + 3000, timeout_s=timeout_s)
    res = extract_result(dom)
    if res is None:
        raise BrowserError("the probe page did not report (chromium did not run its script)")
    t = [x for x in res.get("times", []) if isinstance(x, (int, float))]
    res["advancing"] = len(t) >= 2 and t[-1] > t[0]
    res["plays"] = bool(res.get("readyState", 0) >= 2 and res["advancing"] and not res.get("error"))
    return res
