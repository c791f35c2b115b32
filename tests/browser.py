"""A headless Chromium driven through its DevTools protocol, for the viewer tests.

It launches the system's ``chromium`` (Debian's package; never a downloaded browser) with a fresh profile and
``--remote-debugging-port=0``, reads the port Chromium chose from ``DevToolsActivePort`` in the profile, opens one
page and speaks the protocol over a WebSocket (the ``websockets`` package, which viser already requires). It does
what the tests need and no more: navigate, set the viewport, evaluate JavaScript, real mouse input (clicks and
drags dispatched as browser input events, so they go through the page's own controls) and PNG screenshots.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import subprocess
import tempfile
import time
import urllib.request

import numpy as np

CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-default-apps",
    "--disable-extensions",
    "--mute-audio",
    "--hide-scrollbars",
]


def find_chromium() -> str | None:
    """Path of the system Chromium, or None."""
    for name in ("chromium", "chromium-browser"):
        p = shutil.which(name)
        if p:
            return p
    return None


class CDPError(RuntimeError):
    pass


class Browser:
    """One headless Chromium with one page (context manager)."""

    def __init__(self, executable: str | None = None, *, width: int = 1000, height: int = 640, timeout: float = 30.0):
        self.executable = executable or find_chromium()
        if self.executable is None:
            raise FileNotFoundError("chromium is not installed (apt-get install chromium)")
        self.width, self.height = int(width), int(height)
        self.timeout = float(timeout)
        self.profile = tempfile.mkdtemp(prefix="codgs-view-chromium-")
        self.proc = None
        self.ws = None
        self._id = 0
        self.events: list[dict] = []

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> "Browser":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self) -> None:
        from websockets.sync.client import connect

        args = [
            self.executable,
            *CHROMIUM_FLAGS,
            f"--user-data-dir={self.profile}",
            "--remote-debugging-port=0",
            "--remote-debugging-address=127.0.0.1",
            f"--window-size={self.width},{self.height}",
            "about:blank",
        ]
        self.proc = subprocess.Popen(
            args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL
        )
        port_file = os.path.join(self.profile, "DevToolsActivePort")
        end = time.monotonic() + self.timeout
        while not (os.path.isfile(port_file) and open(port_file).read().strip().count("\n") >= 1):
            if self.proc.poll() is not None:
                raise CDPError(f"chromium exited with status {self.proc.returncode} before opening its DevTools port")
            if time.monotonic() > end:
                raise CDPError("chromium did not open its DevTools port")
            time.sleep(0.05)
        port = int(open(port_file).read().split()[0])
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
            pages = [t for t in json.load(r) if t.get("type") == "page"]
        if not pages:
            raise CDPError("chromium has no page target")
        self.ws = connect(pages[0]["webSocketDebuggerUrl"], max_size=None, open_timeout=10)
        self.call("Page.enable")
        self.call("Runtime.enable")
        self.set_viewport(self.width, self.height)

    def close(self) -> None:
        if self.ws is not None:
            try:
                self.ws.close()
            except Exception:  # noqa: BLE001
                pass
            self.ws = None
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        shutil.rmtree(self.profile, ignore_errors=True)

    # ------------------------------------------------------------------ protocol
    def call(self, method: str, **params) -> dict:
        """Send one command and return its result (events that arrive meanwhile are kept in :attr:`events`)."""
        self._id += 1
        mid = self._id
        self.ws.send(json.dumps({"id": mid, "method": method, "params": params}))
        end = time.monotonic() + self.timeout
        while True:
            left = end - time.monotonic()
            if left <= 0:
                raise CDPError(f"{method}: no answer within {self.timeout:.0f} s")
            msg = json.loads(self.ws.recv(timeout=left))
            if msg.get("id") == mid:
                if "error" in msg:
                    raise CDPError(f"{method}: {msg['error'].get('message')}")
                return msg.get("result", {})
            self.events.append(msg)
            del self.events[:-200]

    def set_viewport(self, width: int, height: int) -> None:
        self.width, self.height = int(width), int(height)
        self.call(
            "Emulation.setDeviceMetricsOverride",
            width=self.width,
            height=self.height,
            deviceScaleFactor=1,
            mobile=False,
        )

    def goto(self, url: str) -> None:
        self.call("Page.navigate", url=url)

    def evaluate(self, expression: str):
        """The value of a JavaScript expression (awaited when it is a promise; JSON-serialisable values only)."""
        r = self.call("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in r:
            raise CDPError(
                f"javascript: {r['exceptionDetails'].get('text')} "
                f"{r['exceptionDetails'].get('exception', {}).get('description', '')}"
            )
        return r.get("result", {}).get("value")

    def wait_for(self, expression: str, timeout: float = 30.0, interval: float = 0.2):
        """Poll a JavaScript expression until it is truthy (a script error, e.g. while the page loads, counts as not
        yet); returns its value."""
        end = time.monotonic() + timeout
        last = None
        while True:
            try:
                v = self.evaluate(expression)
            except CDPError as e:
                v, last = None, e
            if v:
                return v
            if time.monotonic() > end:
                raise CDPError(
                    f"timed out after {timeout:.0f} s waiting for: {expression}"
                    + (f" (last error: {last})" if last else "")
                )
            time.sleep(interval)

    # ------------------------------------------------------------------ input
    def mouse(self, kind: str, x: float, y: float, *, buttons: int = 0, button: str = "none", clicks: int = 0) -> None:
        self.call(
            "Input.dispatchMouseEvent",
            type=kind,
            x=float(x),
            y=float(y),
            button=button,
            buttons=buttons,
            clickCount=clicks,
        )

    def click(self, x: float, y: float) -> None:
        self.mouse("mouseMoved", x, y)
        self.mouse("mousePressed", x, y, button="left", buttons=1, clicks=1)
        self.mouse("mouseReleased", x, y, button="left", buttons=0, clicks=1)

    def drag(self, x0: float, y0: float, x1: float, y1: float, *, steps: int = 12, pause: float = 0.02) -> None:
        """A left-button drag from (x0, y0) to (x1, y1) in ``steps`` moves (an orbit on the viewer's canvas)."""
        self.mouse("mouseMoved", x0, y0)
        self.mouse("mousePressed", x0, y0, button="left", buttons=1, clicks=1)
        for k in range(1, steps + 1):
            a = k / steps
            self.mouse("mouseMoved", x0 + a * (x1 - x0), y0 + a * (y1 - y0), button="left", buttons=1)
            time.sleep(pause)
        self.mouse("mouseReleased", x1, y1, button="left", buttons=0, clicks=1)

    def element_centre(self, selector_js: str):
        """(x, y) centre of the element a JavaScript expression returns, scrolled into view first; None when there is
        no such element or it is not displayed."""
        return self.evaluate(
            f"(() => {{ const e = ({selector_js}); if (!e) return null; e.scrollIntoView({{block: 'center'}});"
            f" const r = e.getBoundingClientRect();"
            f" return (r.width > 0 && r.height > 0) ? [r.x + r.width / 2, r.y + r.height / 2] : null; }})()"
        )

    def choose(self, label_js: str, option: str, timeout: float = 15.0) -> None:
        """Open the dropdown that ``label_js`` returns and click its displayed option ``option`` (real mouse events)."""
        c = self.element_centre(label_js)
        if not c:
            raise CDPError(f"no dropdown {label_js}")
        self.click(*c)
        opt = self.wait_for(
            "(() => { const o = [...document.querySelectorAll('[role=option]')].find(o => o.textContent.trim() === "
            f"{json.dumps(option)} && o.getBoundingClientRect().width > 0); if (!o) return null; "
            f"o.scrollIntoView({{block: 'nearest'}});"
            " const r = o.getBoundingClientRect(); return [r.x + r.width / 2, r.y + r.height / 2]; })()",
            timeout,
        )
        self.click(*opt)

    def click_button(self, label: str, timeout: float = 15.0) -> None:
        """Click the visible button whose text is ``label`` with a real mouse event."""
        js = (
            "[...document.querySelectorAll('button')]"
            f".find(b => b.textContent.trim() === {json.dumps(label)} && b.offsetParent !== null)"
        )
        end = time.monotonic() + timeout
        while True:
            c = self.element_centre(js)
            if c:
                self.click(*c)
                return
            if time.monotonic() > end:
                raise CDPError(f"no visible button {label!r}")
            time.sleep(0.2)

    # ------------------------------------------------------------------ output
    def screenshot(self) -> np.ndarray:
        """uint8 [H,W,3] RGB of the viewport."""
        import cv2

        data = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        return np.ascontiguousarray(bgr[:, :, ::-1])

    def screenshot_png(self, path: str) -> None:
        with open(path, "wb") as f:
            f.write(base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"]))
