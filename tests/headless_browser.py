"""A headless Chromium for tests: open a page, take screenshots over the DevTools protocol (CDP).

WebGL runs on SwiftShader (software), so no GPU or display is needed. Chromium comes from the system
(Debian's ``chromium`` package; ``.ci/run`` installs it); the CDP connection uses ``websockets``, which the
``view`` extra brings with viser.
"""

from __future__ import annotations

import base64
import io
import itertools
import json
import os
import shutil
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np

CANDIDATES = ("chromium", "chromium-browser", "google-chrome")


def find_chromium() -> str | None:
    """Path of a Chromium binary (``DEXTELE_CHROMIUM`` first), or None."""
    explicit = os.environ.get("DEXTELE_CHROMIUM")
    if explicit:
        return explicit if Path(explicit).is_file() else None
    return next((p for p in map(shutil.which, CANDIDATES) if p), None)


class HeadlessChromium:
    """One headless Chromium showing one page.

    Args:
        url: The page.
        size: Window (width, height) [px].
        binary: The Chromium executable.
    """

    def __init__(self, url: str, size: tuple[int, int] = (1000, 700), binary: str | None = None):
        from websockets.sync.client import connect

        self._profile = tempfile.TemporaryDirectory(prefix="dextele-chromium-")
        args = [binary or find_chromium(), "--headless=new", "--no-sandbox", "--disable-gpu-sandbox",
                "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                "--no-first-run", "--no-default-browser-check", "--disable-extensions", "--hide-scrollbars",
                "--disable-background-timer-throttling", "--disable-renderer-backgrounding",
                "--disable-backgrounding-occluded-windows",
                f"--window-size={size[0]},{size[1]}", "--remote-debugging-port=0",
                f"--user-data-dir={self._profile.name}", url]
        self.process = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        port_file = Path(self._profile.name) / "DevToolsActivePort"
        deadline = time.monotonic() + 20
        while not (port_file.is_file() and port_file.read_text().strip()):
            if time.monotonic() > deadline or self.process.poll() is not None:
                self.close()
                raise RuntimeError("headless Chromium did not start (no DevToolsActivePort)")
            time.sleep(0.1)
        port = int(port_file.read_text().split()[0])
        pages = []
        while not pages:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=5) as response:
                pages = [p for p in json.load(response) if p.get("type") == "page"]
            if time.monotonic() > deadline:
                self.close()
                raise RuntimeError("headless Chromium opened no page")
            time.sleep(0.1)
        self._ws = connect(pages[0]["webSocketDebuggerUrl"], max_size=None, open_timeout=10)
        self._ids = itertools.count(1)
        # The window size includes the (invisible) browser frame; fix the page's own size exactly.
        self.call("Emulation.setDeviceMetricsOverride", width=size[0], height=size[1], deviceScaleFactor=1,
                  mobile=False)

    def call(self, method: str, **params) -> dict:
        """Send one CDP command and return its result."""
        call_id = next(self._ids)
        self._ws.send(json.dumps({"id": call_id, "method": method, "params": params}))
        while True:
            message = json.loads(self._ws.recv(timeout=30))
            if message.get("id") == call_id:
                if "error" in message:
                    raise RuntimeError(f"CDP {method}: {message['error']}")
                return message.get("result", {})

    def screenshot(self, path: Path | None = None) -> np.ndarray:
        """The page as an [H, W, 3] uint8 RGB array (also written to ``path`` as PNG when given)."""
        from PIL import Image

        png = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
        if path is not None:
            Path(path).write_bytes(png)
        return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))

    def close(self) -> None:
        """Stop Chromium and remove its profile."""
        ws = getattr(self, "_ws", None)
        if ws is not None:
            ws.close()
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self._profile.cleanup()

    def __enter__(self) -> "HeadlessChromium":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
