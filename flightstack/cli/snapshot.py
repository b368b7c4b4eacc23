"""`mars view --png`: the recording's designed view rendered without a display.

Rerun's own web viewer (the one its SDK ships) is served on loopback with the recordings, opened
in a headless Chromium (Debian's ``chromium``, found on the PATH or named by ``MARS_CHROMIUM``)
that draws WebGL in software (SwiftShader), driven by Playwright; the picture is taken once the
view has settled (the same picture three times in a row, 2 s apart) or at the time limit. The
viewer's server and the browser are ended whatever happens.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote

from flightstack.runtime.children import dies_with_parent

BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
VIEWPORT = (1600, 900)  # CSS pixels of the picture
SETTLE_POLL_S = 2.0  # how often the view is compared with itself
SETTLED_REPEATS = 3  # this many identical pictures in a row: settled
TIME_LIMIT_S = 480.0  # the picture is taken by then, settled or not (the demo: 3-4 min)
SERVER_START_S = 30.0
# a coloured pixel: its channels spread by more than this (the layout's greys spread by a few)
COLOURED_CHROMA = 60
# and the view shows data when more than this share of its pixels are coloured: measured 2.2
# and 2.5 % in the designed views of two flights (series, boxes, paths), 0.13 % in the layout
# with no data (the viewer's own blue buttons and warning)
DRAWN_FRACTION = 5e-3


class SnapshotError(RuntimeError):
    """What is missing for a headless picture (a browser, Playwright) or what failed."""


@dataclass(frozen=True)
class Snapshot:
    path: Path
    settled: bool  # the view stopped changing before the time limit
    seconds: float  # from opening the page to the picture


def find_browser() -> str:
    """The Chromium to drive: ``MARS_CHROMIUM``, else the first of `BROWSERS` on the PATH."""
    named = os.environ.get("MARS_CHROMIUM")
    if named:
        if not (Path(named).is_file() and os.access(named, os.X_OK)):
            raise SnapshotError(f"MARS_CHROMIUM={named} is not an executable")
        return named
    for name in BROWSERS:
        found = shutil.which(name)
        if found:
            return found
    raise SnapshotError("no Chromium found for the headless view: install Debian's chromium "
                        "(`make browser`, or apt-get install chromium) or name one with "
                        "MARS_CHROMIUM")


def _free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait_listening(port: int, server: subprocess.Popen, log: Path) -> None:
    deadline = time.monotonic() + SERVER_START_S
    while time.monotonic() < deadline:
        if server.poll() is not None:
            raise SnapshotError(f"the Rerun viewer's server ended (exit {server.returncode}): "
                                f"{log.read_text(errors='replace')[-800:]}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.2)
    raise SnapshotError(f"the Rerun viewer's server did not listen on port {port} within "
                        f"{SERVER_START_S:g} s")


def _end(server: subprocess.Popen) -> None:
    """The server's whole process group, politely then firmly."""
    if server.poll() is not None:
        return
    try:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=3)
    except (ProcessLookupError, subprocess.TimeoutExpired):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(server.pid, signal.SIGKILL)
        server.wait(timeout=3)


def render_png(recordings: list[str], out: Path, time_limit_s: float = TIME_LIMIT_S
               ) -> Snapshot:
    """The recordings (one flight's files) as the viewer shows them on first load, to ``out``."""
    browser = find_browser()
    try:
        from playwright.sync_api import Error as PlaywrightError
        from playwright.sync_api import sync_playwright
    except ImportError as exc:
        raise SnapshotError("Playwright is missing (pip install playwright)") from exc
    rerun = shutil.which("rerun") or str(Path(sys.executable).parent / "rerun")
    grpc_port, web_port = _free_tcp_port(), _free_tcp_port()
    with tempfile.TemporaryDirectory(prefix="mars-view-") as tmp:
        log = Path(tmp) / "rerun.log"
        with open(log, "wb") as log_file:
            server = subprocess.Popen(
                [rerun, "--web-viewer", "--bind", "127.0.0.1", "--port", str(grpc_port),
                 "--web-viewer-port", str(web_port), "--renderer", "webgl",
                 *[str(Path(r).resolve()) for r in recordings]],
                stdout=log_file, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                env=os.environ | {"BROWSER": "true"},  # serve only: open no browser of its own
                start_new_session=True, preexec_fn=dies_with_parent(signal.SIGKILL))
        try:
            _wait_listening(web_port, server, log)
            _wait_listening(grpc_port, server, log)
            proxy = quote(f"rerun+http://127.0.0.1:{grpc_port}/proxy", safe="")
            url = f"http://127.0.0.1:{web_port}/?url={proxy}"
            with sync_playwright() as pw:
                chrome = pw.chromium.launch(
                    executable_path=browser, headless=True,
                    args=["--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                          "--ignore-gpu-blocklist"])
                try:
                    page = chrome.new_page(viewport={"width": VIEWPORT[0],
                                                     "height": VIEWPORT[1]})
                    t0 = time.monotonic()
                    page.goto(url, wait_until="load", timeout=60_000)
                    # the viewer's canvas is shown once its code runs (the loading text before)
                    page.wait_for_selector("#the_canvas_id.visible", state="attached",
                                           timeout=time_limit_s * 1e3)
                    png, settled = _settle(page, t0 + time_limit_s)
                    seconds = time.monotonic() - t0
                except PlaywrightError as exc:
                    raise SnapshotError(f"the browser failed: {exc}") from exc
                finally:
                    chrome.close()
        finally:
            _end(server)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(png)
    return Snapshot(out, settled, seconds)


def _drawn(png: bytes) -> bool:
    """Whether the picture shows data: the viewer's layout is grey, its series are coloured, so
    an empty layout (the data not yet streamed in, which a busy machine can hold for longer
    than the settling takes) has no coloured pixels."""
    import io

    import numpy as np
    from PIL import Image

    rgb = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)
    chroma = rgb.max(axis=2) - rgb.min(axis=2)
    return float((chroma > COLOURED_CHROMA).mean()) > DRAWN_FRACTION


def _settle(page, deadline: float) -> tuple[bytes, bool]:
    """Pictures every `SETTLE_POLL_S` until `SETTLED_REPEATS` in a row are identical and show
    data (the viewer has loaded everything and stopped drawing changes) or ``deadline``."""
    last, same = b"", 0
    while True:
        time.sleep(SETTLE_POLL_S)
        png = page.screenshot()
        same = same + 1 if png == last else 0
        last = png
        if same >= SETTLED_REPEATS - 1 and _drawn(png):
            return png, True
        if time.monotonic() >= deadline:
            return png, False
