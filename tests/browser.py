"""Headless Chromium for the report tests, driven by Playwright for Python.

Playwright drives Debian's own ``chromium`` (``executable_path``; no browser download):
:func:`ensure_chromium` finds it, installing it with ``apt-get`` when ``/usr/bin/chromium`` is
missing (the tests run as root; ``scripts/setup.sh`` installs it too). :func:`open_page` loads a
local HTML file in a fresh headless browser with no network (every host name resolves to nothing,
and every request that is not the page itself or a ``data:`` URI is aborted) and records

* console messages, failed requests and uncaught exceptions,
* every network request the page makes (URL),
* JavaScript dialogs (``alert``) that opened (accepted, so the page never blocks),
* for every ``<img>``: whether it decoded (``img.decode()`` resolved, ``naturalWidth > 0``),

and writes a full-page screenshot. Nothing here contacts anything but the local file.
"""

from __future__ import annotations

import json
import os
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

CHROMIUM = "/usr/bin/chromium"

ARGS = [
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
        """Console errors (and failed requests), and uncaught exceptions."""
        out = [c["text"] for c in self.console if c["level"] in ("error", "assert")]
        return out + self.exceptions

    @property
    def external_requests(self) -> list[str]:
        """Requests for anything but the page itself and data: URIs."""
        return [u for u in self.requests if not (u.startswith("data:") or u == self.url)]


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
        Expressions evaluated after load, in order (promises awaited); results in ``evaluations``,
        an expression that throws is recorded in ``exceptions``.
    timeout : float
        Seconds for the browser to start, the page to load and each evaluation.
    """
    from playwright.sync_api import Error as PlaywrightError
    from playwright.sync_api import sync_playwright

    exe = ensure_chromium()
    url = Path(html).resolve().as_uri()
    rep = PageReport(url=url)
    ms = timeout * 1000

    def on_route(route: Any) -> None:
        u = route.request.url
        if u == url or u.startswith("data:"):
            route.continue_()
        else:
            route.abort()

    def on_dialog(d: Any) -> None:
        rep.dialogs.append(d.message)
        d.accept()

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=exe, headless=True, args=ARGS, timeout=ms)
        try:
            page = browser.new_page(viewport={"width": width, "height": 900}, device_scale_factor=1)
            page.set_default_timeout(ms)
            page.on("console", lambda m: rep.console.append({"level": m.type, "text": m.text}))
            page.on("pageerror", lambda e: rep.exceptions.append(str(e)))
            page.on("request", lambda r: rep.requests.append(r.url))
            page.on("requestfailed", lambda r: rep.console.append(
                {"level": "error", "text": f"network: {r.failure} {r.url[:120]}"}))
            page.on("dialog", on_dialog)
            page.route("**/*", on_route)
            page.goto(url, wait_until="load", timeout=ms)
            rep.images = json.loads(page.evaluate(_IMAGES_JS))
            for name, expr in (evaluate or {}).items():
                try:
                    rep.evaluations[name] = page.evaluate(expr)
                except PlaywrightError as exc:
                    rep.exceptions.append(f"evaluate {name}: {exc.message.splitlines()[0]}")
                    rep.evaluations[name] = None
            page.wait_for_timeout(500)
            if screenshot is not None:
                screenshot.parent.mkdir(parents=True, exist_ok=True)
                page.screenshot(path=str(screenshot), full_page=True)
                rep.screenshot = screenshot
            page.wait_for_timeout(200)
        finally:
            browser.close()
    return rep
