"""Rerun viewers: find or start one, check that one listens, stream to it, and give up on
one that stalls instead of hanging (rerun-sdk waits for a viewer's stream when it is
freed, so open streams are counted here)."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from urllib.parse import urlparse

import rerun as rr

from ..errors import InputError, ViewerStalled

DEFAULT_PORT = 9876
VIEWER_FLUSH_TIMEOUT_S = 15.0  # longest wait for a viewer to take the data
_NO_SPAWN = "run without --spawn (saving a recording with --rrd FILE)"  # the way out when no viewer starts
VIEWER_PATHS = ("/proxy", "/relay")  # a viewer's gRPC endpoint: /relay from rerun-sdk 0.47, /proxy before (and still)

def _probe(host: str, port: int, timeout: float) -> OSError | None:
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return None
    except OSError as exc:
        return exc


def viewer_url(connect_url: str, timeout: float = 1.0) -> str:
    """Check that a Rerun viewer listens at ``connect_url`` (``rerun+http://host:port/proxy``
    or ``/relay``, ``host:port``, or a port on this machine); returns the gRPC URL.
    InputError (one line) if the URL names no viewer's endpoint or none answers within
    ``timeout`` s."""
    url = connect_url.strip()
    if url.isascii() and url.lstrip("+-").isdigit() and not url.isdigit():  # a signed number: no host, no port
        raise InputError(f"--connect {connect_url}: not a port; use the viewer's port (1 to 65535, default "
                         f"{DEFAULT_PORT}) or rerun+http://HOST:PORT/proxy")
    if url.isascii() and url.isdigit():  # a bare port, as `rerun --connect` takes it
        url = f"127.0.0.1:{url}"
    if "://" not in url:
        url = f"rerun+http://{url}"
    try:
        u = urlparse(url)
        host, port = u.hostname, DEFAULT_PORT if u.port is None else u.port
    except ValueError as exc:
        raise InputError(f"--connect {connect_url}: not a viewer URL ({exc}); use rerun+http://HOST:PORT/proxy") from None
    if u.scheme not in ("rerun+http", "rerun+https", "rerun", "http", "https") or not host:
        raise InputError(f"--connect {connect_url}: not a viewer URL; use rerun+http://HOST:PORT/proxy")
    if port == 0:
        raise InputError(f"--connect {connect_url}: port 0 names no viewer; use the viewer's port (default "
                         f"{DEFAULT_PORT})")
    path = u.path.rstrip("/") or "/proxy"
    if path not in VIEWER_PATHS or u.query or u.fragment:  # rerun itself would refuse it only once streaming
        tail = url.split("://", 1)[1][len(u.netloc):]  # what follows HOST:PORT, as given
        raise InputError(f"--connect {connect_url}: a viewer's URL ends in /proxy or /relay, not '{tail}'; "
                         "use rerun+http://HOST:PORT/proxy")
    err = _probe(host, port, timeout)
    if err is not None:
        raise InputError(f"--connect {connect_url}: no Rerun viewer answers at {host}:{port} ({err.strerror or err}); "
                         "start one with `rerun`, or run without --connect (saving a recording with --rrd FILE)")
    scheme = "rerun+https" if u.scheme in ("rerun+https", "https") else "rerun+http"
    netloc = f"[{host}]" if ":" in host else host  # an IPv6 address
    return f"{scheme}://{netloc}:{port}{path}"


def viewer_executable() -> str | None:
    """The ``rerun`` viewer binary: on PATH or beside this Python (a venv's bin/)."""
    found = shutil.which("rerun")
    if found:
        return found
    beside = Path(sys.executable).parent / ("rerun.exe" if os.name == "nt" else "rerun")
    return str(beside) if beside.is_file() else None


def spawn_viewer(port: int = DEFAULT_PORT, timeout: float = 10.0) -> str:
    """Start a Rerun viewer (or find one already on ``port``) and return its gRPC URL.

    Fails fast with InputError, and never hangs, when there is no viewer binary, no
    display, or the viewer does not listen within ``timeout`` s.
    """
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    if _probe("127.0.0.1", port, 0.5) is None:
        return url  # a viewer already listens there
    exe = viewer_executable()
    if exe is None:
        raise InputError("--spawn: the Rerun viewer `rerun` is not on PATH; `pip install rerun-sdk` provides it, "
                         f"or {_NO_SPAWN}")
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise InputError("--spawn: no display to open the Rerun viewer on (DISPLAY and WAYLAND_DISPLAY are unset); "
                         "run without --spawn (saving a recording with --rrd FILE to open elsewhere), or --connect to a running "
                         "viewer")
    proc = subprocess.Popen([exe, "--port", str(port)], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True, env={**os.environ, "RERUN_APP_ONLY": "true"})
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise InputError(f"--spawn: the Rerun viewer exited at once (status {proc.returncode}); "
                             f"{_NO_SPAWN}")
        if _probe("127.0.0.1", port, 0.3) is None:
            return url
        time.sleep(0.2)
    with contextlib.suppress(ProcessLookupError):  # gone meanwhile
        os.killpg(proc.pid, signal.SIGTERM)  # its session: `rerun` may be a script that started the binary
    raise InputError(f"--spawn: the Rerun viewer did not listen on port {port} within {timeout:.0f} s; "
                     f"{_NO_SPAWN}")


# the recordings with a viewer's gRPC sink not yet closed, held here: freeing one waits for its viewer
_viewer_streams: list = []


def check_one_viewer(spawn: bool, connect_url: str | None) -> None:
    """InputError if both ``--spawn`` and ``--connect`` are given."""
    if spawn and connect_url is not None:
        raise InputError("--spawn and --connect both name a viewer; choose one")


def open_viewer_stream(rec: rr.RecordingStream, url: str, blueprint) -> None:
    """Send ``rec`` to the viewer at ``url`` (from :func:`viewer_url` or
    :func:`spawn_viewer`), counted open until :func:`flush_to_viewer` closes it."""
    try:
        sink = rr.GrpcSink(url)
    except RuntimeError as exc:  # an endpoint rerun cannot parse
        raise InputError(f"viewer at {url}: {first_line(exc)}; use rerun+http://HOST:PORT/proxy") from None
    _viewer_streams.append(rec)
    rec.set_sinks(sink, default_blueprint=blueprint)


def viewer_stream_open() -> bool:
    """Whether a viewer's stream is open: rerun-sdk waits for that viewer when the stream
    is freed and at exit, so a program leaving on an error should end with ``os._exit``."""
    return bool(_viewer_streams)



def first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def flush_to_viewer(rec: rr.RecordingStream, url: str, saved=None) -> None:
    """Send what ``rec`` holds to the viewer at ``url`` and close the stream, waiting at most
    ``VIEWER_FLUSH_TIMEOUT_S`` for each. A viewer that does not take the data raises
    :class:`~..errors.ViewerStalled` and the stream is left open (closing it would wait for
    the viewer without end); ``saved``: the .rrd file already written, for the message.
    The sending runs aside, so that Ctrl-C and SIGTERM reach the caller meanwhile."""
    kept = f"; the recording was saved to {saved}" if saved else "; save a recording with --rrd FILE instead"
    failed: list = []

    def send() -> None:
        try:
            rec.flush(timeout_sec=VIEWER_FLUSH_TIMEOUT_S)
        except RuntimeError as exc:  # a gRPC sink that broke or timed out
            failed.append(exc)
            return
        rec.disconnect()  # the flush can return once the data is in the socket; this waits for the viewer

    sender = threading.Thread(target=send, name="rerun-flush", daemon=True)
    sender.start()
    sender.join(2 * VIEWER_FLUSH_TIMEOUT_S)
    if failed:
        raise ViewerStalled(f"viewer at {url}: streaming failed ({first_line(failed[0])}){kept}")
    if sender.is_alive():
        raise ViewerStalled(f"viewer at {url}: it took the connection but does not answer{kept}")
    _viewer_streams[:] = [r for r in _viewer_streams if r is not rec]


