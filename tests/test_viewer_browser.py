"""End-to-end check that rerun's web viewer renders a recording in headless Chromium.

A tiny recording (one saturated red image) is served with `rerun --serve-web` on free
loopback ports, Chromium is driven over `--remote-debugging-pipe` (stdlib only, no
websocket client needed) and the page is screenshotted until the red image shows up.
WebGL runs on Chromium's software rasterizer (SwiftShader); it needs real wall-clock time,
which is why `--screenshot --virtual-time-budget` gave a blank page.
"""

from __future__ import annotations

import base64
import json
import os
import select
import shutil
import socket
import subprocess
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np
import pytest

CHROMIUM = Path("/usr/bin/chromium")
DEADLINE_S = 120.0  # hard cap on the whole test; every blocking call below is bounded by it
VIEWPORT = (1280, 800)


def _free_loopback_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _write_recording(path: Path) -> None:
    """A recording whose only content is a pure-red 96x64 image, easy to find in pixels."""
    rr = pytest.importorskip("rerun")
    rec = rr.RecordingStream("flownorm_vo_browser_test")
    rec.save(str(path))
    image = np.zeros((64, 96, 3), dtype=np.uint8)
    image[..., 0] = 255
    rec.log("camera/image", rr.Image(image))
    rec.flush()
    rec.disconnect()


class _CdpPipe:
    """Minimal Chrome DevTools Protocol client over --remote-debugging-pipe (fds 3 and 4)."""

    def __init__(self, user_data_dir: Path, deadline: float) -> None:
        self._deadline = deadline
        to_chrome_r, self._to_chrome = os.pipe()
        self._from_chrome, from_chrome_w = os.pipe()

        def _wire_fds() -> None:
            os.dup2(to_chrome_r, 3)
            os.dup2(from_chrome_w, 4)

        args = [
            str(CHROMIUM), "--headless", "--no-sandbox", "--disable-background-networking",
            "--disable-component-update", "--disable-sync", "--no-first-run",
            f"--user-data-dir={user_data_dir}", "--remote-debugging-pipe",
            f"--window-size={VIEWPORT[0]},{VIEWPORT[1]}", "about:blank",
        ]
        self.proc = subprocess.Popen(
            args, pass_fds=(3, 4), preexec_fn=_wire_fds, start_new_session=True,
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )
        os.close(to_chrome_r)
        os.close(from_chrome_w)
        self._buf = b""
        self._next_id = 0

    def call(self, method: str, params: dict[str, Any] | None = None,
             session: str | None = None) -> dict[str, Any]:
        """Send one command and wait (bounded by the deadline) for its reply."""
        self._next_id += 1
        msg: dict[str, Any] = {"id": self._next_id, "method": method, "params": params or {}}
        if session is not None:
            msg["sessionId"] = session
        os.write(self._to_chrome, json.dumps(msg).encode() + b"\0")
        while True:
            while b"\0" in self._buf:
                raw, self._buf = self._buf.split(b"\0", 1)
                reply = json.loads(raw)
                if reply.get("id") == self._next_id:
                    if "error" in reply:
                        raise RuntimeError(f"{method}: {reply['error']}")
                    return reply["result"]
            left = self._deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"no reply to {method} before the deadline")
            ready, _, _ = select.select([self._from_chrome], [], [], min(left, 1.0))
            if ready:
                chunk = os.read(self._from_chrome, 1 << 20)
                if not chunk:
                    raise RuntimeError("chromium closed the debugging pipe")
                self._buf += chunk

    def close(self) -> None:
        _stop(self.proc)
        os.close(self._to_chrome)
        os.close(self._from_chrome)


def _stop(proc: subprocess.Popen[bytes]) -> None:
    """End a process we started (its own session, so its children go too)."""
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, 15)
            proc.wait(timeout=10)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            os.killpg(proc.pid, 9)
            proc.wait(timeout=10)


def _wait_http(url: str, deadline: float) -> None:
    while True:
        try:
            with urllib.request.urlopen(url, timeout=2):
                return
        except (urllib.error.URLError, ConnectionError, TimeoutError):
            if time.monotonic() > deadline:
                raise TimeoutError(f"{url} did not answer") from None
            time.sleep(0.5)


def _red_pixels(png: bytes) -> tuple[int, float]:
    """(number of pure-red-ish pixels, grey-level std) of a PNG screenshot."""
    import cv2

    bgr = cv2.imdecode(np.frombuffer(png, dtype=np.uint8), cv2.IMREAD_COLOR)
    b, g, r = (bgr[..., i].astype(np.int16) for i in range(3))
    red = int(np.count_nonzero((r > 200) & (g < 60) & (b < 60)))
    return red, float(bgr.std())


@pytest.mark.skipif(not CHROMIUM.exists(), reason="needs /usr/bin/chromium")
def test_web_viewer_renders_recording_in_headless_chromium(tmp_path: Path) -> None:
    rerun_cli = shutil.which("rerun")
    if rerun_cli is None:
        pytest.skip("needs the rerun CLI (rerun-sdk)")
    deadline = time.monotonic() + DEADLINE_S
    rrd = tmp_path / "tiny.rrd"
    _write_recording(rrd)
    web_port, grpc_port = _free_loopback_port(), _free_loopback_port()
    server = subprocess.Popen(
        [rerun_cli, "--bind", "127.0.0.1", "--serve-web", "--web-viewer-port", str(web_port),
         "--port", str(grpc_port), "--renderer", "webgl", str(rrd)],
        start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    browser: _CdpPipe | None = None
    red, std = 0, 0.0
    try:
        base = f"http://127.0.0.1:{web_port}"
        _wait_http(base + "/", deadline)
        url = (f"{base}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc_port}%2Fproxy"
               "&renderer=webgl")
        browser = _CdpPipe(tmp_path / "chromium-profile", deadline)
        target = browser.call("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = browser.call("Target.attachToTarget",
                               {"targetId": target, "flatten": True})["sessionId"]
        browser.call("Emulation.setDeviceMetricsOverride",
                     {"width": VIEWPORT[0], "height": VIEWPORT[1], "deviceScaleFactor": 1,
                      "mobile": False}, session)
        browser.call("Page.navigate", {"url": url}, session)
        # The wasm viewer on SwiftShader takes ~10-20 s to show data; poll until it does.
        while time.monotonic() < deadline - 10:
            time.sleep(3.0)
            shot = browser.call("Page.captureScreenshot", {"format": "png"}, session)
            red, std = _red_pixels(base64.b64decode(shot["data"]))
            if red > 20_000 and std > 10.0:
                break
    finally:
        if browser is not None:
            browser.close()
        _stop(server)
    # A blank/unrendered page is one flat colour (std ~2); the logged image covers a large
    # part of the single 2-D view the viewer opens for it.
    assert std > 10.0, f"screenshot looks blank (std {std:.1f})"
    assert red > 20_000, f"logged red image not visible ({red} red pixels)"
