"""Drive headless Debian `chromium` over the DevTools protocol, in real time, to test pages.

Why not devkit.browser.dump_dom: in virtual time (`--virtual-time-budget`) media playback and
requestAnimationFrame do not advance evenly (measured: 4 frames and 0.31 s of video in 1.3 s of
virtual time), so synchronised playback cannot be tested that way. Here chromium runs with
`--remote-debugging-pipe` (NUL-separated JSON on file descriptors 3 and 4): no websocket client
or extra package is needed. Pages are driven with `evaluate`; every uncaught exception, console
error/warning and browser log error (failed loads, CSP violations) is collected in `Page.errors`;
downloads can be directed to a folder.
"""

from __future__ import annotations

import json
import os
import queue
import shutil
import subprocess
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from devkit.browser import BrowserError, find_chromium

FLAGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run", "--no-default-browser-check",
    "--disable-extensions", "--mute-audio", "--autoplay-policy=no-user-gesture-required",
    "--disable-background-timer-throttling", "--disable-renderer-backgrounding",
)


def _exe() -> str:
    exe = find_chromium()
    if exe is None:
        raise BrowserError("chromium not found; install the Debian package `chromium` "
                           "(or set FLOWREEL_CHROMIUM to a Chrome/Chromium binary)")
    return exe


def _high_fd(fd: int) -> int:
    """Duplicate `fd` to a number >= 10 and close the original."""
    import fcntl

    new = fcntl.fcntl(fd, fcntl.F_DUPFD, 10)
    os.close(fd)
    return new


def _url(target: str | Path) -> str:
    s = str(target)
    return s if "://" in s or s.startswith("about:") else Path(s).resolve().as_uri()


class Chromium:
    """A headless chromium driven over the DevTools protocol (pipe transport). Use as a context
    manager; `open(path)` returns a Page."""

    def __init__(self, timeout_s: float = 30.0, extra_flags: tuple[str, ...] = ()):
        self.timeout_s = timeout_s
        self._profile = tempfile.TemporaryDirectory(prefix="flowreel-chromium-")
        to_child_r, self._to_child = os.pipe()
        self._from_child, from_child_w = os.pipe()
        # Move the child's ends above 9 so that the redirections below cannot clash with fds 3/4.
        to_child_r, from_child_w = (_high_fd(to_child_r), _high_fd(from_child_w))
        exe = _exe()
        args = [*FLAGS, f"--user-data-dir={self._profile.name}", "--remote-debugging-pipe", *extra_flags,
                "about:blank"]
        # bash maps our pipe ends onto fds 3 (commands in) and 4 (replies out), then execs chromium
        # (dash cannot redirect fds above 9).
        script = f'exec "$0" "$@" 3<&{to_child_r} 4>&{from_child_w} {to_child_r}<&- {from_child_w}>&-'
        self._stderr = tempfile.TemporaryFile()
        shell = shutil.which("bash") or "/bin/bash"
        self.proc = subprocess.Popen([shell, "-c", script, exe, *args], pass_fds=(to_child_r, from_child_w),
                                     stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=self._stderr)
        os.close(to_child_r)
        os.close(from_child_w)
        self._next_id = 0
        self._lock = threading.Lock()
        self._replies: dict[int, queue.Queue] = {}
        self._listeners: list[tuple[str | None, Any]] = []
        self._reader = threading.Thread(target=self._read_loop, daemon=True)
        self._reader.start()
        self.send("Browser.getVersion")

    # -- transport
    def _read_loop(self) -> None:
        buf = b""
        with os.fdopen(self._from_child, "rb", buffering=0) as fh:
            while True:
                try:
                    chunk = fh.read(65536)
                except OSError:
                    chunk = b""
                if not chunk:
                    break
                buf += chunk
                while b"\0" in buf:
                    raw, buf = buf.split(b"\0", 1)
                    try:
                        msg = json.loads(raw)
                    except ValueError:
                        continue
                    if "id" in msg:
                        q = self._replies.get(msg["id"])
                        if q is not None:
                            q.put(msg)
                    else:
                        for session, fn in list(self._listeners):
                            if session is None or msg.get("sessionId") == session:
                                fn(msg)
        for q in list(self._replies.values()):
            q.put({"error": {"message": "chromium exited"}})

    def send(self, method: str, params: dict | None = None, session: str | None = None,
             timeout_s: float | None = None) -> dict:
        """Send one DevTools command and wait for its result (raises BrowserError on an error reply)."""
        with self._lock:
            self._next_id += 1
            mid = self._next_id
            q: queue.Queue = queue.Queue()
            self._replies[mid] = q
        msg: dict[str, Any] = {"id": mid, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        try:
            os.write(self._to_child, json.dumps(msg).encode() + b"\0")
        except OSError as exc:
            raise BrowserError(f"chromium is not running ({exc}); stderr:\n{self.stderr_tail()}") from None
        try:
            reply = q.get(timeout=timeout_s or self.timeout_s)
        except queue.Empty:
            raise BrowserError(f"chromium did not answer {method} within {timeout_s or self.timeout_s:.0f} s") from None
        finally:
            self._replies.pop(mid, None)
        if "error" in reply:
            raise BrowserError(f"chromium: {method} failed: {reply['error'].get('message')}\n{self.stderr_tail()}")
        return reply.get("result", {})

    def stderr_tail(self) -> str:
        try:
            self._stderr.seek(0)
            return self._stderr.read().decode("utf-8", "replace")[-2000:]
        except (OSError, ValueError):
            return ""

    # -- pages
    def open(self, target: str | Path, download_dir: str | Path | None = None) -> "Page":
        """Open `target` (path or URL) in a new tab and wait for its load event."""
        tid = self.send("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = self.send("Target.attachToTarget", {"targetId": tid, "flatten": True})["sessionId"]
        page = Page(self, session)
        if download_dir is not None:
            self.send("Browser.setDownloadBehavior", {"behavior": "allow", "downloadPath": str(download_dir),
                                                      "eventsEnabled": True})
        page.navigate(_url(target))
        return page

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.send("Browser.close", timeout_s=5)
            except BrowserError:
                pass
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        try:
            os.close(self._to_child)
        except OSError:
            pass
        self._stderr.close()
        self._profile.cleanup()

    def __enter__(self) -> "Chromium":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Page:
    """One tab. `errors` lists every JavaScript exception, console error/warning and browser log
    error seen since the page was opened."""

    def __init__(self, browser: Chromium, session: str):
        self.browser = browser
        self.session = session
        self.errors: list[str] = []
        self._loaded = threading.Event()
        browser._listeners.append((session, self._on_event))
        for domain in ("Page", "Runtime", "Log"):
            self.send(f"{domain}.enable")

    def send(self, method: str, params: dict | None = None) -> dict:
        return self.browser.send(method, params, session=self.session)

    def _on_event(self, msg: dict) -> None:
        method, p = msg.get("method"), msg.get("params", {})
        if method == "Page.loadEventFired":
            self._loaded.set()
        elif method == "Runtime.exceptionThrown":
            d = p.get("exceptionDetails", {})
            desc = (d.get("exception") or {}).get("description") or d.get("text")
            self.errors.append(f"exception: {desc} ({d.get('url', '')}:{d.get('lineNumber')})")
        elif method == "Runtime.consoleAPICalled" and p.get("type") in ("error", "warning", "assert"):
            args = " ".join(str(a.get("value", a.get("description", ""))) for a in p.get("args", []))
            self.errors.append(f"console.{p.get('type')}: {args}")
        elif method == "Log.entryAdded":
            e = p.get("entry", {})
            if e.get("level") in ("error", "warning"):
                self.errors.append(f"log {e.get('level')} ({e.get('source')}): {e.get('text')} {e.get('url', '')}".strip())

    def navigate(self, url: str, timeout_s: float = 30.0) -> None:
        self._loaded.clear()
        res = self.send("Page.navigate", {"url": url})
        if res.get("errorText"):
            raise BrowserError(f"cannot open {url}: {res['errorText']}")
        if not self._loaded.wait(timeout_s):
            raise BrowserError(f"{url} did not finish loading within {timeout_s:.0f} s")

    def evaluate(self, expression: str, await_promise: bool = True) -> Any:
        """Evaluate a JavaScript expression in the page and return its JSON value."""
        res = self.send("Runtime.evaluate", {"expression": expression, "returnByValue": True,
                                             "awaitPromise": await_promise, "userGesture": True})
        if "exceptionDetails" in res:
            d = res["exceptionDetails"]
            desc = (d.get("exception") or {}).get("description") or d.get("text")
            raise BrowserError(f"page script failed: {desc}")
        return res.get("result", {}).get("value")

    def screenshot(self, path: str | Path, width: int = 1366, height: int = 768, full_page: bool = False) -> Path:
        """Save a PNG of the page at a laptop-sized viewport (CSS pixels)."""
        import base64

        self.send("Emulation.setDeviceMetricsOverride", {"width": width, "height": height,
                                                         "deviceScaleFactor": 1, "mobile": False})
        res = self.send("Page.captureScreenshot", {"format": "png", "captureBeyondViewport": full_page})
        Path(path).write_bytes(base64.b64decode(res["data"]))
        return Path(path)

    def wait_for(self, expression: str, timeout_s: float = 15.0, poll_s: float = 0.05) -> Any:
        """Poll `expression` until it is truthy; return its value (BrowserError on timeout)."""
        end = time.monotonic() + timeout_s
        while True:
            v = self.evaluate(expression)
            if v:
                return v
            if time.monotonic() > end:
                raise BrowserError(f"timed out after {timeout_s:.0f} s waiting for: {expression}")
            time.sleep(poll_s)
