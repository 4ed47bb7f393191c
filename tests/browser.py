"""Headless Chromium for the report tests, driven over the DevTools protocol.

:func:`ensure_chromium` finds Debian's ``chromium`` (installing it with ``apt-get`` when
``/usr/bin/chromium`` is missing: the tests run as root). :func:`open_page` loads a local
HTML file in a fresh headless browser (``--headless --no-sandbox``, no network: every host
name resolves to nothing) and drives it through ``--remote-debugging-pipe`` (JSON messages
terminated by NUL on file descriptors 3 and 4), recording

* console messages, log entries and uncaught exceptions,
* every network request the page makes (URL and scheme),
* JavaScript dialogs (``alert``) that opened,
* for every ``<img>``: whether it decoded (``img.decode()`` resolved, ``naturalWidth > 0``),

and writes a full-page screenshot. Nothing here contacts anything but the local file.
"""

from __future__ import annotations

import base64
import fcntl
import json
import os
import select
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

CHROMIUM = "/usr/bin/chromium"

FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-default-apps",
    "--disable-extensions",
    "--disable-domain-reliability",
    "--disable-client-side-phishing-detection",
    "--disable-features=Translate,OptimizationHints,MediaRouter,DialMediaRouteProvider",
    "--no-first-run",
    "--no-default-browser-check",
    "--metrics-recording-only",
    "--mute-audio",
    "--host-resolver-rules=MAP * ~NOTFOUND",   # no name resolves: nothing can leave the machine
    "--remote-debugging-pipe",
]


def ensure_chromium() -> str:
    """Path of Debian's chromium, installed with apt-get when missing (``apt-get update`` once on failure)."""
    if os.access(CHROMIUM, os.X_OK):
        return CHROMIUM
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    cmd = ["apt-get", "install", "-y", "--no-install-recommends", "chromium"]
    if subprocess.run(cmd, env=env, capture_output=True).returncode != 0:
        subprocess.run(["apt-get", "update"], env=env, capture_output=True, check=True)
        subprocess.run(cmd, env=env, capture_output=True, check=True)
    if not os.access(CHROMIUM, os.X_OK):
        raise RuntimeError("chromium is not installed after apt-get install chromium")
    return CHROMIUM


@dataclass
class PageReport:
    """What the browser saw while loading one page."""

    url: str
    console: list[dict[str, Any]] = field(default_factory=list)      # {level, text}
    exceptions: list[str] = field(default_factory=list)
    requests: list[str] = field(default_factory=list)                # every URL requested
    dialogs: list[str] = field(default_factory=list)                 # alert/confirm messages
    images: list[dict[str, Any]] = field(default_factory=list)       # {src, ok, width, height}
    screenshot: Path | None = None
    evaluations: dict[str, Any] = field(default_factory=dict)

    @property
    def errors(self) -> list[str]:
        """Console errors/warnings of level error, and uncaught exceptions."""
        out = [c["text"] for c in self.console if c["level"] in ("error", "assert")]
        return out + self.exceptions

    @property
    def external_requests(self) -> list[str]:
        """Requests for anything but the page itself and data: URIs."""
        return [u for u in self.requests if not (u.startswith("data:") or u == self.url)]


def _stderr_target() -> Any:
    """Chromium's stderr: a file when CHROMIUM_LOG names one (debugging), else discarded."""
    path = os.environ.get("CHROMIUM_LOG")
    return open(path, "ab") if path else subprocess.DEVNULL


class _Pipe:
    """The DevTools protocol over ``--remote-debugging-pipe``."""

    def __init__(self, proc: subprocess.Popen, rfd: int, wfd: int):
        self.proc, self.rfd, self.wfd = proc, rfd, wfd
        self.buf = b""
        self.next_id = 0
        self.events: list[dict[str, Any]] = []

    def send(self, method: str, params: dict | None = None, session: str | None = None,
             timeout: float = 30.0) -> dict[str, Any]:
        self.next_id += 1
        mid = self.next_id
        msg: dict[str, Any] = {"id": mid, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        os.write(self.wfd, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + timeout
        while True:
            for m in self._read(deadline):
                if m.get("id") == mid:
                    if "error" in m:
                        raise RuntimeError(f"{method}: {m['error']}")
                    return m.get("result", {})
                self.events.append(m)

    def wait_event(self, method: str, timeout: float = 30.0) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        seen = 0
        while True:
            for m in self.events[seen:]:
                if m.get("method") == method:
                    return m
            seen = len(self.events)
            self.events.extend(self._read(deadline))

    def drain(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        try:
            while True:
                self.events.extend(self._read(deadline))
        except TimeoutError:
            pass

    def _read(self, deadline: float) -> list[dict[str, Any]]:
        while b"\0" not in self.buf:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError("no answer from chromium")
            r, _, _ = select.select([self.rfd], [], [], left)
            if not r:
                continue
            chunk = os.read(self.rfd, 1 << 20)
            if not chunk:
                raise RuntimeError(f"chromium closed the pipe (exit {self.proc.poll()})")
            self.buf += chunk
        *msgs, self.buf = self.buf.split(b"\0")
        out = [json.loads(m) for m in msgs if m]
        for m in out:
            if m.get("method") == "Page.javascriptDialogOpening":   # dismiss, or the page blocks
                self.next_id += 1
                reply = {"id": self.next_id, "method": "Page.handleJavaScriptDialog",
                         "params": {"accept": True}, "sessionId": m.get("sessionId")}
                os.write(self.wfd, json.dumps(reply).encode() + b"\0")
        return out


_IMAGES_JS = """
(async () => {
  const out = [];
  for (const img of Array.from(document.images)) {
    let ok = true;
    try { await img.decode(); } catch (e) { ok = false; }
    out.push({src: img.src.slice(0, 40), ok: ok && img.naturalWidth > 0,
              width: img.naturalWidth, height: img.naturalHeight});
  }
  return JSON.stringify(out);
})()
"""


def open_page(html: Path, screenshot: Path | None = None, width: int = 1280,
              evaluate: dict[str, str] | None = None, timeout: float = 60.0) -> PageReport:
    """Load ``html`` in headless chromium and report what happened.

    Parameters
    ----------
    html : Path
        The local page.
    screenshot : Path, optional
        Where to write a full-page PNG screenshot (``width`` CSS pixels wide).
    evaluate : dict name → JS expression, optional
        Expressions evaluated after load (promises awaited); results in ``evaluations``.
    """
    exe = ensure_chromium()
    url = Path(html).resolve().as_uri()
    rep = PageReport(url=url)
    profile = tempfile.mkdtemp(prefix="chromium-profile-")
    to_child_r, to_child_w = os.pipe()
    from_child_r, from_child_w = os.pipe()

    # the child reads commands on fd 3 and writes answers on fd 4 (redirected by bash from
    # copies at fd >= 10, so that the redirections cannot clobber each other)
    cr, cw = fcntl.fcntl(to_child_r, fcntl.F_DUPFD, 10), fcntl.fcntl(from_child_w, fcntl.F_DUPFD, 10)
    for fd in (to_child_r, from_child_w):
        os.close(fd)
    redirect = f'exec "$0" "$@" 3<&{cr} 4>&{cw} {cr}<&- {cw}>&-'
    proc = subprocess.Popen(["/bin/bash", "-c", redirect, exe, *FLAGS, f"--user-data-dir={profile}",
                             f"--window-size={width},900", "about:blank"],
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=_stderr_target(),
                            pass_fds=(cr, cw))
    os.close(cr)
    os.close(cw)
    cdp = _Pipe(proc, from_child_r, to_child_w)
    try:
        targets = cdp.send("Target.getTargets", timeout=timeout)["targetInfos"]
        page = next(t for t in targets if t["type"] == "page")
        sid = cdp.send("Target.attachToTarget", {"targetId": page["targetId"], "flatten": True})["sessionId"]
        for dom in ("Page", "Runtime", "Log", "Network"):
            cdp.send(f"{dom}.enable", session=sid)
        cdp.send("Emulation.setDeviceMetricsOverride",
                 {"width": width, "height": 900, "deviceScaleFactor": 1, "mobile": False}, session=sid)
        cdp.send("Page.navigate", {"url": url}, session=sid)
        cdp.wait_event("Page.loadEventFired", timeout=timeout)
        res = cdp.send("Runtime.evaluate", {"expression": _IMAGES_JS, "awaitPromise": True,
                                            "returnByValue": True}, session=sid, timeout=timeout)
        rep.images = json.loads(res["result"]["value"])
        for name, expr in (evaluate or {}).items():
            r = cdp.send("Runtime.evaluate", {"expression": expr, "awaitPromise": True,
                                              "returnByValue": True}, session=sid, timeout=timeout)
            if "exceptionDetails" in r:
                rep.exceptions.append(f"evaluate {name}: {r['exceptionDetails'].get('text')}")
            rep.evaluations[name] = r.get("result", {}).get("value")
        cdp.drain(0.5)
        if screenshot is not None:
            shot = cdp.send("Page.captureScreenshot", {"format": "png", "captureBeyondViewport": True},
                            session=sid, timeout=timeout)
            screenshot.parent.mkdir(parents=True, exist_ok=True)
            screenshot.write_bytes(base64.b64decode(shot["data"]))
            rep.screenshot = screenshot
        cdp.drain(0.2)
        try:
            cdp.send("Browser.close", timeout=5)
        except (RuntimeError, TimeoutError):
            pass
    finally:
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        os.close(from_child_r)
        os.close(to_child_w)
        shutil.rmtree(profile, ignore_errors=True)
    _collect(cdp.events, rep)
    return rep


def _collect(events: list[dict[str, Any]], rep: PageReport) -> None:
    for ev in events:
        m, p = ev.get("method"), ev.get("params", {})
        if m == "Runtime.consoleAPICalled":
            text = " ".join(str(a.get("value", a.get("description", ""))) for a in p.get("args", []))
            rep.console.append({"level": p.get("type"), "text": text})
        elif m == "Log.entryAdded":
            e = p.get("entry", {})
            rep.console.append({"level": e.get("level"), "text": f"{e.get('source')}: {e.get('text')} {e.get('url', '')}"})
        elif m == "Runtime.exceptionThrown":
            d = p.get("exceptionDetails", {})
            rep.exceptions.append(d.get("exception", {}).get("description") or d.get("text", "exception"))
        elif m == "Network.requestWillBeSent":
            rep.requests.append(p.get("request", {}).get("url", ""))
        elif m == "Page.javascriptDialogOpening":
            rep.dialogs.append(p.get("message", ""))
