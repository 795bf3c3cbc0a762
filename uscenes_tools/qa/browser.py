"""Headless Chromium driven over the DevTools protocol on a pipe (no extra packages).

Used to check that a QA report renders (no broken images) and to take its screenshot for the
docs and the tests. Chromium is started with ``--remote-debugging-pipe``: it reads protocol
commands from file descriptor 3 and writes replies and events to descriptor 4, each message a
JSON object terminated by a NUL byte. Optional at run time: only callers that want a browser
need a ``chromium`` binary (Debian's ``chromium`` package).
"""

from __future__ import annotations

import base64
import fcntl
import json
import logging
import os
import select
import shutil
import signal
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import UScenesError

log = logging.getLogger(__name__)

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "chrome")
CHROMIUM_FLAGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run", "--hide-scrollbars",
    "--remote-debugging-pipe",
)

# Counts the images that did not decode: a broken data: URI has naturalWidth 0.
BROKEN_IMAGES_JS = (
    "Array.from(document.images).filter(i => !i.complete || i.naturalWidth === 0)"
    ".map(i => i.alt || i.src.slice(0, 60))"
)


class BrowserError(UScenesError):
    """Chromium could not be started or did not answer as expected."""


@dataclass(frozen=True)
class PageCheck:
    """What the browser saw of a page."""

    title: str
    num_images: int
    broken_images: tuple[str, ...]  # alt text (or src head) of images that did not decode
    height_px: int
    screenshot_png: bytes


def find_chromium() -> str | None:
    """Path of a Chromium binary on PATH, or None."""
    for name in CHROMIUM_NAMES:
        path = shutil.which(name)
        if path:
            return path
    return None


class _Pipe:
    """One DevTools connection over the pipe: send a command, wait for its reply."""

    def __init__(self, write_fd: int, read_fd: int) -> None:
        self._write_fd, self._read_fd = write_fd, read_fd
        self._buffer = b""
        self._next_id = 0

    def call(self, method: str, session: str | None = None, timeout_s: float = 30.0,
             **params: Any) -> dict[str, Any]:
        self._next_id += 1
        message: dict[str, Any] = {"id": self._next_id, "method": method, "params": params}
        if session:
            message["sessionId"] = session
        os.write(self._write_fd, json.dumps(message).encode() + b"\0")
        reply = self._wait(lambda m: m.get("id") == self._next_id, timeout_s, method)
        if "error" in reply:
            raise BrowserError(f"chromium: {method} failed: {reply['error']}")
        return reply.get("result", {})

    def _wait(self, match: Any, timeout_s: float, what: str) -> dict[str, Any]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            message = self._read_message(deadline)
            if message is None:
                break
            if match(message):
                return message  # anything else (events) is not needed here
        raise BrowserError(f"chromium: no answer to {what} within {timeout_s:.0f} s")

    def _read_message(self, deadline: float) -> dict[str, Any] | None:
        while b"\0" not in self._buffer:
            ready, _, _ = select.select([self._read_fd], [], [], max(0.0, deadline - time.monotonic()))
            if not ready:
                return None
            chunk = os.read(self._read_fd, 1 << 20)
            if not chunk:
                raise BrowserError("chromium closed the DevTools pipe (did it crash?)")
            self._buffer += chunk
        raw, _, self._buffer = self._buffer.partition(b"\0")
        return json.loads(raw)


def check_page(html_path: Path, width_px: int = 1280, chromium: str | None = None,
               timeout_s: float = 60.0) -> PageCheck:
    """Open ``html_path`` in headless Chromium; report broken images and a full-page screenshot."""
    binary = chromium or find_chromium()
    if binary is None:
        raise BrowserError("no chromium binary on PATH (Debian: apt-get install chromium)")
    # ignore_cleanup_errors: a last line of defence; _stop already waits for every chromium
    # process, so nothing should still be writing into the profile when it is removed.
    with tempfile.TemporaryDirectory(prefix="uscenes-chromium-", ignore_cleanup_errors=True) as profile:
        to_browser_r, to_browser_w = os.pipe()
        from_browser_r, from_browser_w = os.pipe()
        proc = _start(binary, profile, to_browser_r, from_browser_w)
        os.close(to_browser_r)
        os.close(from_browser_w)
        try:
            return _inspect(_Pipe(to_browser_w, from_browser_r), Path(html_path), width_px, timeout_s)
        finally:
            os.close(to_browser_w)
            os.close(from_browser_r)
            _stop(proc)


def _start(binary: str, profile: str, command_fd: int, reply_fd: int) -> subprocess.Popen[bytes]:
    """Start Chromium with our pipe ends on its descriptors 3 (commands) and 4 (replies)."""

    # pass_fds keeps 3 and 4 open through the child's close-fds step; dup2 puts ours there,
    # via copies above 9 so that neither end can overwrite the other on the way.
    def wire_fds() -> None:
        high_command = fcntl.fcntl(command_fd, fcntl.F_DUPFD, 10)
        high_reply = fcntl.fcntl(reply_fd, fcntl.F_DUPFD, 10)
        os.dup2(high_command, 3)
        os.dup2(high_reply, 4)

    args = [binary, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", "about:blank"]
    log.debug("starting %s", " ".join(args))
    # Chromium leaves scratch directories in $TMPDIR; keep them inside the profile we delete.
    env = {**os.environ, "TMPDIR": profile}
    # Its own process group, so that _stop can end the renderer, GPU and utility children too.
    return subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, preexec_fn=wire_fds, pass_fds=(3, 4), env=env,
                            process_group=0)


def _stop(proc: subprocess.Popen[bytes], timeout_s: float = 10.0) -> None:
    """End Chromium and all its children, and wait until they are gone.

    Terminating only the browser process leaves children that may still write into the profile
    for a moment, and removing the profile then fails with "Directory not empty" (seen in CI).
    """
    _signal_group(proc.pid, signal.SIGTERM)
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    # Then the children: SIGTERM went to them too; SIGKILL whatever is left after a while.
    # Bounded, because zombies that nobody reaps still count as group members.
    for sig in (None, signal.SIGKILL):
        if sig is not None:
            _signal_group(proc.pid, sig)
        deadline = time.monotonic() + timeout_s / 2
        while _signal_group(proc.pid, 0) and time.monotonic() < deadline:
            time.sleep(0.05)


def _signal_group(pgid: int, sig: int) -> bool:
    """Send ``sig`` to process group ``pgid``; False when the group no longer exists."""
    try:
        os.killpg(pgid, sig)
    except ProcessLookupError:
        return False
    except PermissionError:  # a zombie-only group on some kernels: nothing left to stop
        return False
    return True


def _inspect(pipe: _Pipe, html_path: Path, width_px: int, timeout_s: float) -> PageCheck:
    target = pipe.call("Target.createTarget", url="about:blank", timeout_s=timeout_s)
    session = pipe.call("Target.attachToTarget", targetId=target["targetId"], flatten=True)["sessionId"]
    pipe.call("Emulation.setDeviceMetricsOverride", session, width=width_px, height=900,
              deviceScaleFactor=1, mobile=False)
    url = html_path.resolve().as_uri()
    pipe.call("Page.navigate", session, url=url)
    _wait_loaded(pipe, session, url, timeout_s)
    title = _evaluate(pipe, session, "document.title")
    num_images = _evaluate(pipe, session, "document.images.length")
    broken = _evaluate(pipe, session, BROKEN_IMAGES_JS)
    height = _evaluate(pipe, session, "document.documentElement.scrollHeight")
    shot = pipe.call("Page.captureScreenshot", session, format="png", captureBeyondViewport=True,
                     timeout_s=timeout_s)
    return PageCheck(title=str(title), num_images=int(num_images), broken_images=tuple(broken),
                     height_px=int(height), screenshot_png=base64.b64decode(shot["data"]))


def _wait_loaded(pipe: _Pipe, session: str, url: str, timeout_s: float) -> None:
    """Poll until the document at ``url`` has loaded (images included).

    Polling the document itself, rather than waiting for a load event, cannot be fooled by a
    late event of the initial about:blank page.
    """
    loaded = f"location.href === {json.dumps(url)} && document.readyState === 'complete'"
    deadline = time.monotonic() + timeout_s
    while not _evaluate(pipe, session, loaded):
        if time.monotonic() > deadline:
            raise BrowserError(f"chromium: {url} did not finish loading within {timeout_s:.0f} s")
        time.sleep(0.05)


def _evaluate(pipe: _Pipe, session: str, expression: str) -> Any:
    result = pipe.call("Runtime.evaluate", session, expression=expression, returnByValue=True)
    if "exceptionDetails" in result:
        raise BrowserError(f"chromium: {expression!r} raised {result['exceptionDetails']}")
    return result["result"].get("value")
