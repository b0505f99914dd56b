"""Neuroglancer's own client in headless Chromium, on 127.0.0.1 only, for the interop tests.

The static client that the ``neuroglancer`` wheel bundles is its Python-integration build: it
must be served under ``/v/TOKEN/`` and takes its state from the Python server of that wheel
(it refuses to start otherwise). So the wheel's own server (:class:`neuroglancer.Viewer`, bound
to 127.0.0.1) serves the client and holds the state, and Debian's Chromium opens the viewer's
URL. The data never go through that server: the state's layer source is a ``zarr3://http://``
URL that the browser's Neuroglancer fetches itself. Screenshots are Neuroglancer's own
(:meth:`neuroglancer.Viewer.async_screenshot`): the client sends one only once every visible
chunk is drawn, so no fixed wait is needed. (Chromium's ``--screenshot`` flag with
``--virtual-time-budget`` shoots before the first chunk arrives.)
"""

from __future__ import annotations

import contextlib
import io
import os
import shutil
import signal
import subprocess
import tempfile
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import neuroglancer
import neuroglancer.server
import numpy as np
from PIL import Image

# Software WebGL: SwiftShader through ANGLE (``--enable-unsafe-swiftshader``: Chromium no longer falls
# back to it by itself). Nothing talks to anything but 127.0.0.1: every other host name resolves to
# nothing, and the background services that would phone home are off.
CHROMIUM_FLAGS = (
    "--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
    "--ignore-gpu-blocklist", "--no-first-run", "--no-default-browser-check", "--disable-extensions",
    "--disable-background-networking", "--disable-component-update", "--disable-sync", "--disable-default-apps",
    "--disable-domain-reliability", "--disable-client-side-phishing-detection", "--disable-breakpad",
    "--disable-crash-reporter", "--metrics-recording-only", "--safebrowsing-disable-auto-update",
    "--disable-features=Translate,OptimizationHints,MediaRouter,DialMediaRouteProvider,AutofillServerCommunication",
    "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1", "--hide-scrollbars", "--mute-audio",
    "--enable-logging=stderr", "--v=0",  # the page's console lines go to the log kept for failures
)


def chromium() -> str:
    """Debian's ``chromium`` (tests/run.sh installs it)."""
    for name in ("chromium", "chromium-browser"):
        found = shutil.which(name)
        if found is not None:
            return found
    raise FileNotFoundError("no chromium on PATH: tests/run.sh installs Debian's chromium package")


@dataclass
class Browser:
    """A Neuroglancer viewer and the headless Chromium that shows it."""

    viewer: neuroglancer.Viewer
    log: Path

    def log_tail(self, lines: int = 30) -> str:
        """The browser's last log lines (console messages, load errors), Chromium's D-Bus chatter left out."""
        text = self.log.read_text(errors="replace").splitlines()
        return "\n".join([line for line in text if "dbus" not in line][-lines:])

    def screenshot(self, timeout: float = 40.0) -> tuple[np.ndarray, dict[str, Any]]:
        """Neuroglancer's screenshot of its canvas (RGB, rows top to bottom) once every visible chunk is
        drawn, and the resolution metadata of that reply (per layer, the resolution it was drawn at)."""
        done = threading.Event()
        reply: list[Any] = []
        statistics: list[dict[str, Any]] = [{}]

        def keep(answer: Any) -> None:
            reply.append(answer)
            done.set()

        self.viewer.async_screenshot(keep, statistics_callback=lambda s: statistics.__setitem__(0, s.to_json()))
        if not done.wait(timeout):
            raise TimeoutError(f"Neuroglancer sent no screenshot in {timeout} s; state {self.viewer.state.to_json()}; "
                               f"chunk statistics {statistics[0].get('total')}; browser log:\n{self.log_tail()}")
        image = Image.open(io.BytesIO(reply[0].screenshot.image)).convert("RGB")
        return np.asarray(image), reply[0].screenshot.resolution_metadata.to_json()


@contextlib.contextmanager
def neuroglancer_in_chromium(size: tuple[int, int]) -> Iterator[Browser]:
    """Neuroglancer's Python server on 127.0.0.1 with one viewer, shown by headless Chromium on a canvas
    of ``size`` (width, height) pixels with no UI controls or panel borders (the canvas is the data
    panel); the browser's process group and the server are stopped on exit."""
    neuroglancer.set_server_bind_address("127.0.0.1", 0)
    with contextlib.ExitStack() as stack:
        stack.callback(neuroglancer.server.stop)
        viewer = neuroglancer.Viewer()
        with viewer.config_state.txn() as config:
            config.show_ui_controls = False
            config.show_panel_borders = False
            config.viewer_size = list(size)
        folder = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="haarvol-chromium-")))
        log = stack.enter_context(open(folder / "chromium.log", "wb"))  # closed by the stack
        window = f"--window-size={size[0] + 64},{size[1] + 64}"  # room around the fixed-size canvas
        process = subprocess.Popen(
            [chromium(), *CHROMIUM_FLAGS, window, f"--user-data-dir={folder / 'profile'}", viewer.get_viewer_url()],
            stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        stack.callback(_kill_group, process)
        yield Browser(viewer, folder / "chromium.log")


def _kill_group(process: subprocess.Popen[bytes]) -> None:
    """SIGKILL the browser's own process group (its renderer, GPU and utility processes with it)."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(process.pid, signal.SIGKILL)
    process.wait(10)
