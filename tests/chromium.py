"""Open a page in headless Chromium and report what a user would see (tests only).

Talks to Chromium over the DevTools protocol on ``--remote-debugging-pipe`` (fd 3 in,
fd 4 out, NUL-separated JSON), with the standard library only: it loads the page, collects
console errors, uncaught exceptions and failed loads (``Log.entryAdded``), checks that every
``<img>`` decoded (``naturalWidth > 0``), and takes a full-page screenshot.

Where Chromium is absent, ``find_chromium`` skips the calling test, except under CI
(``CI=true``), where `.ci/run` installs it and its absence is a failure.
"""

from __future__ import annotations

import base64
import json
import os
import select
import shutil
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

__all__ = ["PageCheck", "find_chromium", "open_page"]

NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


def find_chromium() -> str:
    """The Chromium executable, or skip (outside CI) / fail (in CI) the calling test."""
    for name in NAMES:
        path = shutil.which(name)
        if path:
            return path
    msg = f"headless Chromium not found (looked for {', '.join(NAMES)} on PATH)"
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(msg + "; .ci/run installs it in CI")
    pytest.skip(msg + "; install it (apt-get install chromium) to run the browser tests")


@dataclass
class PageCheck:
    """What the browser saw: console/log errors, images and their decoded widths."""

    errors: list[str] = field(default_factory=list)
    images: list[tuple[str, int]] = field(default_factory=list)  # (alt, naturalWidth)
    text: str = ""
    screenshot: Path | None = None
    height: int = 0


class _Pipe:
    def __init__(self, proc: subprocess.Popen, wfd: int, rfd: int) -> None:
        self.proc, self.wfd, self.rfd = proc, wfd, rfd
        self.buf = b""
        self.next_id = 0
        self.events: list[dict] = []

    def send(self, method: str, params: dict | None = None, session: str | None = None) -> int:
        self.next_id += 1
        msg = {"id": self.next_id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        os.write(self.wfd, json.dumps(msg).encode() + b"\0")
        return self.next_id

    def _read(self, deadline: float) -> dict:
        while b"\0" not in self.buf:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError("Chromium did not answer in time")
            ready, _, _ = select.select([self.rfd], [], [], left)
            if ready:
                chunk = os.read(self.rfd, 1 << 20)
                if not chunk:
                    raise RuntimeError("Chromium closed the DevTools pipe")
                self.buf += chunk
        raw, self.buf = self.buf.split(b"\0", 1)
        return json.loads(raw)

    def call(
        self,
        method: str,
        params: dict | None = None,
        session: str | None = None,
        timeout: float = 60.0,
    ) -> dict:
        mid = self.send(method, params, session)
        deadline = time.monotonic() + timeout
        while True:
            msg = self._read(deadline)
            if msg.get("id") == mid:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})
            self.events.append(msg)

    def wait_event(self, method: str, timeout: float = 60.0) -> dict:
        deadline = time.monotonic() + timeout
        for i, ev in enumerate(self.events):
            if ev.get("method") == method:
                return self.events.pop(i)
        while True:
            msg = self._read(deadline)
            if msg.get("method") == method:
                return msg
            self.events.append(msg)


def _spawn(chrome: str, profile: Path) -> tuple[subprocess.Popen, int, int]:
    to_chrome_r, to_chrome_w = os.pipe()
    from_chrome_r, from_chrome_w = os.pipe()

    def child() -> None:  # Chromium reads commands on fd 3 and writes replies on fd 4
        a, b = os.dup(to_chrome_r), os.dup(from_chrome_w)
        os.dup2(a, 3)
        os.dup2(b, 4)

    args = [
        chrome,
        "--headless",
        "--disable-gpu",
        "--no-first-run",
        "--no-default-browser-check",
        "--hide-scrollbars",
        f"--user-data-dir={profile}",
        "--remote-debugging-pipe",
        "about:blank",
    ]
    if hasattr(os, "geteuid") and os.geteuid() == 0:
        args.insert(1, "--no-sandbox")  # CI runs as root, where the sandbox cannot start
    # close_fds=False: the pipes are non-inheritable (PEP 446) and close at exec anyway,
    # while fds 3 and 4, made by dup2 in the child, must survive it (close_fds would close
    # them after preexec_fn).
    proc = subprocess.Popen(
        args,
        preexec_fn=child,
        close_fds=False,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    os.close(to_chrome_r)
    os.close(from_chrome_w)
    return proc, to_chrome_w, from_chrome_r


def open_page(page: Path, screenshot: Path | None = None, width: int = 1200) -> PageCheck:
    """Load ``page`` (a local HTML file) in headless Chromium and check it."""
    chrome = find_chromium()
    out = PageCheck(screenshot=screenshot)
    profile = Path(page).parent / ".chromium-profile"
    proc, wfd, rfd = _spawn(chrome, profile)
    try:
        cdp = _Pipe(proc, wfd, rfd)
        target = cdp.call("Target.createTarget", {"url": "about:blank"})["targetId"]
        sid = cdp.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        for domain in ("Page", "Runtime", "Log"):
            cdp.call(f"{domain}.enable", session=sid)
        cdp.call(
            "Emulation.setDeviceMetricsOverride",
            {"width": width, "height": 900, "deviceScaleFactor": 1, "mobile": False},
            session=sid,
        )
        nav = cdp.call("Page.navigate", {"url": Path(page).resolve().as_uri()}, session=sid)
        if nav.get("errorText"):  # the page itself did not load (e.g. no such file)
            out.errors.append(f"navigation: {nav['errorText']}")
        cdp.wait_event("Page.loadEventFired")
        res = cdp.call(
            "Runtime.evaluate",
            {
                "expression": "JSON.stringify({imgs: [...document.images].map(i => "
                "[i.alt, i.complete ? i.naturalWidth : 0]), text: document.body.innerText, "
                "h: document.documentElement.scrollHeight})",
                "returnByValue": True,
            },
            session=sid,
        )
        info = json.loads(res["result"]["value"])
        out.images = [(a, int(w)) for a, w in info["imgs"]]
        out.text = info["text"]
        out.height = int(info["h"])
        if screenshot is not None:
            shot = cdp.call(
                "Page.captureScreenshot",
                {
                    "format": "png",
                    "captureBeyondViewport": True,
                    "clip": {"x": 0, "y": 0, "width": width, "height": out.height, "scale": 1},
                },
                session=sid,
            )
            Path(screenshot).write_bytes(base64.b64decode(shot["data"]))
        # Console errors, uncaught exceptions and failed loads, in the order they came.
        for ev in cdp.events:
            m, p = ev.get("method"), ev.get("params", {})
            if m == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
                out.errors.append(
                    " ".join(
                        str(a.get("value", a.get("description", ""))) for a in p.get("args", [])
                    )
                )
            elif m == "Runtime.exceptionThrown":
                out.errors.append(p.get("exceptionDetails", {}).get("text", "exception"))
            elif m == "Log.entryAdded" and p.get("entry", {}).get("level") == "error":
                out.errors.append(p["entry"].get("text", "log error"))
        try:
            cdp.call("Browser.close", timeout=10)
        except (RuntimeError, TimeoutError):
            pass
    finally:
        os.close(wfd)
        os.close(rfd)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        shutil.rmtree(profile, ignore_errors=True)
    return out
