"""Drive a system Chromium headless over the DevTools protocol, standard library only.

Used by ``viewer.screenshot`` and the viewer tests. The browser is started with
``--remote-debugging-pipe``: it reads NUL-terminated JSON commands on fd 3 and writes replies and
events on fd 4, so no port, websocket library or browser download is needed. WebGL runs on
SwiftShader (software), so it renders on machines without a GPU or display.
"""

from __future__ import annotations

import base64
import fcntl
import itertools
import json
import os
import queue
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

_FLAGS = (
    "--headless", "--no-sandbox", "--disable-gpu-sandbox", "--no-first-run",
    "--no-default-browser-check", "--disable-background-networking", "--disable-component-update",
    "--disable-sync", "--disable-quic", "--disable-extensions", "--disable-dev-shm-usage",
    "--mute-audio", "--hide-scrollbars", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
    "--remote-debugging-pipe",
)


def find_chromium(explicit: str | None = None) -> str | None:
    """The browser to use: ``explicit``, $FACEMOCAP_CHROMIUM, or the first Chromium on PATH."""
    for cand in (explicit, os.environ.get("FACEMOCAP_CHROMIUM")):
        if cand:
            return cand if os.path.isfile(cand) else shutil.which(cand)
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        found = shutil.which(name)
        if found:
            return found
    return None


class BrowserError(RuntimeError):
    """The browser failed to start, answered with an error, or a page reported errors."""


class Chromium:
    """A headless Chromium process; ``with Chromium() as b: tab = b.open_html(page)``."""

    def __init__(self, executable: str | None = None, *, timeout: float = 60.0,
                 flags: tuple[str, ...] = ()):
        exe = find_chromium(executable)
        if exe is None:
            raise BrowserError("no Chromium found: install the `chromium` package, or pass its "
                               "path / set FACEMOCAP_CHROMIUM")
        self.timeout = timeout
        self._dir = tempfile.mkdtemp(prefix="facemocap-chromium-")
        # The browser talks on fds 3 (commands in) and 4 (replies out). Without a preexec_fn
        # (which forces a fork(), unsafe in a multithreaded process such as one running JAX), a
        # small Python trampoline moves the pipe ends there and execs the browser; the ends are
        # first lifted to fds >= 10 so that neither move clobbers the other.
        to_child_r, self._to_child = os.pipe()
        self._from_child, from_child_w = os.pipe()
        hi_r = fcntl.fcntl(to_child_r, fcntl.F_DUPFD_CLOEXEC, 10)
        hi_w = fcntl.fcntl(from_child_w, fcntl.F_DUPFD_CLOEXEC, 10)
        for fd in (to_child_r, from_child_w):
            os.close(fd)
        argv = [exe, *_FLAGS, *flags, f"--user-data-dir={self._dir}/profile", "about:blank"]
        trampoline = (f"import os, sys; os.dup2({hi_r}, 3); os.dup2({hi_w}, 4); "
                      f"os.close({hi_r}); os.close({hi_w}); os.execv(sys.argv[1], sys.argv[1:])")
        self._log = open(os.path.join(self._dir, "stderr.log"), "wb")  # noqa: SIM115
        try:
            self.proc = subprocess.Popen([sys.executable, "-S", "-c", trampoline, *argv],
                                         stdin=subprocess.DEVNULL, stdout=self._log,
                                         stderr=self._log, pass_fds=(hi_r, hi_w))
        finally:
            os.close(hi_r)
            os.close(hi_w)
        self._ids = itertools.count(1)
        self._replies: dict[int, queue.Queue] = {}
        self._events: list[dict] = []
        self._lock = threading.Lock()
        self._reader = threading.Thread(target=self._read_loop, daemon=True)
        self._reader.start()
        try:
            self.send("Target.setDiscoverTargets", {"discover": True})
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------ protocol
    def _read_loop(self) -> None:
        buf = b""
        while True:
            try:
                chunk = os.read(self._from_child, 1 << 16)
            except OSError:
                chunk = b""
            if not chunk:
                break
            buf += chunk
            *messages, buf = buf.split(b"\0")
            for raw in messages:
                msg = json.loads(raw)
                if "id" in msg:
                    with self._lock:
                        q = self._replies.get(msg["id"])
                    if q is not None:
                        q.put(msg)
                else:
                    with self._lock:
                        self._events.append(msg)
        with self._lock:
            for q in self._replies.values():
                q.put({"error": {"message": "the browser closed the DevTools pipe"}})

    def send(self, method: str, params: dict | None = None, *, session: str | None = None,
             timeout: float | None = None) -> dict:
        msg_id = next(self._ids)
        msg: dict[str, Any] = {"id": msg_id, "method": method, "params": params or {}}
        if session is not None:
            msg["sessionId"] = session
        q: queue.Queue = queue.Queue()
        with self._lock:
            self._replies[msg_id] = q
        os.write(self._to_child, json.dumps(msg).encode() + b"\0")
        try:
            reply = q.get(timeout=self.timeout if timeout is None else timeout)
        except queue.Empty:
            raise BrowserError(f"{method}: no reply from the browser within "
                               f"{self.timeout if timeout is None else timeout:.0f} s"
                               f"{self._stderr_tail()}") from None
        finally:
            with self._lock:
                self._replies.pop(msg_id, None)
        if "error" in reply:
            raise BrowserError(f"{method}: {reply['error'].get('message')}{self._stderr_tail()}")
        return reply.get("result", {})

    def events(self, session: str | None = None) -> list[dict]:
        with self._lock:
            return [e for e in self._events if session is None or e.get("sessionId") == session]

    def _stderr_tail(self) -> str:
        try:
            tail = Path(self._dir, "stderr.log").read_text(errors="replace")[-2000:]
        except OSError:
            return ""
        return f"\nbrowser stderr (tail):\n{tail}" if tail.strip() else ""

    # ------------------------------------------------------------ pages
    def open_html(self, page: str, *, size: tuple[int, int] = (800, 600),
                  name: str = "page.html") -> Tab:
        """Write ``page`` to a file and open its ``file://`` URL in a new tab of ``size``."""
        path = Path(self._dir, name)
        path.write_text(page, encoding="utf-8")
        return self.open_url(path.as_uri(), size=size)

    def open_url(self, url: str, *, size: tuple[int, int] = (800, 600)) -> Tab:
        target = self.send("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = self.send("Target.attachToTarget",
                            {"targetId": target, "flatten": True})["sessionId"]
        tab = Tab(self, session)
        for method in ("Runtime.enable", "Log.enable", "Page.enable"):
            tab.send(method)
        width, height = size
        tab.send("Emulation.setDeviceMetricsOverride",
                 {"width": int(width), "height": int(height), "deviceScaleFactor": 1,
                  "mobile": False})
        tab.send("Page.navigate", {"url": url})
        tab.wait_event("Page.loadEventFired")
        return tab

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                os.write(self._to_child, json.dumps(
                    {"id": next(self._ids), "method": "Browser.close"}).encode() + b"\0")
                self.proc.wait(timeout=5)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait()
        for fd in (self._to_child, self._from_child):
            try:
                os.close(fd)
            except OSError:
                pass
        self._log.close()
        shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self) -> Chromium:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Tab:
    """One page of a ``Chromium``: evaluate JavaScript, collect its errors, take screenshots."""

    def __init__(self, browser: Chromium, session: str):
        self.browser = browser
        self.session = session

    def send(self, method: str, params: dict | None = None, **kw: Any) -> dict:
        return self.browser.send(method, params, session=self.session, **kw)

    def wait_event(self, method: str, timeout: float | None = None) -> dict:
        deadline = time.monotonic() + (self.browser.timeout if timeout is None else timeout)
        while time.monotonic() < deadline:
            for e in self.browser.events(self.session):
                if e.get("method") == method:
                    return e
            time.sleep(0.02)
        raise BrowserError(f"no {method} event within the timeout")

    def evaluate(self, expression: str, *, timeout: float | None = None) -> Any:
        """The JSON value of ``expression`` (promises awaited); a thrown error raises."""
        res = self.send("Runtime.evaluate", {"expression": expression, "returnByValue": True,
                                             "awaitPromise": True}, timeout=timeout)
        if "exceptionDetails" in res:
            d = res["exceptionDetails"]
            text = d.get("exception", {}).get("description") or d.get("text")
            raise BrowserError(f"JavaScript error in {expression[:80]!r}: {text}")
        return res.get("result", {}).get("value")

    def wait_ready(self, timeout: float | None = None) -> None:
        """Wait until ``window.facemocap.ready``; raise early with the page's errors."""
        deadline = time.monotonic() + (self.browser.timeout if timeout is None else timeout)
        while time.monotonic() < deadline:
            state = self.evaluate("(() => { const f = window.facemocap || {};"
                                  " return [!!f.ready, (f.errors || []).length]; })()")
            if state[0]:
                return
            if state[1]:
                self.raise_errors()
            time.sleep(0.05)
        self.raise_errors()
        raise BrowserError("the viewer did not become ready within the timeout")

    def console_errors(self) -> list[str]:
        """Console errors, uncaught exceptions and browser log errors seen on this page."""
        out = []
        for e in self.browser.events(self.session):
            method, p = e.get("method"), e.get("params", {})
            if method == "Runtime.exceptionThrown":
                d = p.get("exceptionDetails", {})
                out.append(d.get("exception", {}).get("description") or d.get("text", "?"))
            elif method == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
                out.append(" ".join(str(a.get("value", a.get("description", "")))
                                    for a in p.get("args", [])))
            elif method == "Log.entryAdded" and p.get("entry", {}).get("level") == "error":
                out.append(p["entry"].get("text", "?"))
        return out

    def errors(self) -> list[str]:
        """``console_errors()`` plus the viewer's own ``window.facemocap.errors``."""
        page = self.evaluate("(window.facemocap && window.facemocap.errors) || []") or []
        return self.console_errors() + [e for e in page if e not in self.console_errors()]

    def raise_errors(self) -> None:
        errs = self.errors()
        if errs:
            raise BrowserError("the page reported errors:\n  " + "\n  ".join(errs))

    def screenshot(self) -> bytes:
        """A PNG of the viewport, after the next frame is drawn."""
        self.evaluate("new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")
        res = self.send("Page.captureScreenshot", {"format": "png"})
        return base64.b64decode(res["data"])
