"""Opening a recording: rerun's native viewer, or its web viewer served on loopback.

``rerun --serve-web`` hosts the web viewer over HTTP and a gRPC proxy that streams the
recording to it. Both listen on ``0.0.0.0`` by default; :func:`serve_web` binds them to
``127.0.0.1`` on ports the OS picks, so nothing is reachable from another machine (on a
headless host, forward the port over SSH: ``ssh -L 9090:127.0.0.1:<port> host``).
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType

__all__ = ["WebViewer", "open_viewer", "optimized_copy", "rerun_cli", "serve_web"]

LOOPBACK = "127.0.0.1"
SERVE_TIMEOUT_S = 30.0
"""How long :func:`serve_web` waits for rerun to say where it listens."""
OPTIMIZE_TIMEOUT_S = 120.0
"""Upper bound on ``rerun rrd optimize`` of one recording."""

_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_WEB_LINE = re.compile(r"Hosting a web-viewer at (http://[^\s]+) - connect at (http://\S+)")
_GRPC_LINE = re.compile(r"Listening for gRPC connections on ([0-9.:]+?)\.?\s")


def rerun_cli() -> list[str]:
    """The command that runs the ``rerun`` CLI of this interpreter's rerun-sdk: the
    ``rerun`` script next to ``sys.executable`` if present, else ``python -m rerun_cli``.
    """
    exe = Path(sys.executable).parent / "rerun"
    if exe.is_file() and os.access(exe, os.X_OK):
        return [str(exe)]
    return [sys.executable, "-m", "rerun_cli"]


def open_viewer(path: str | os.PathLike[str]) -> subprocess.Popen[bytes]:
    """Start the rerun viewer on a recording (``rerun <path>``) and return its process.
    Raises FileNotFoundError if the recording does not exist.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"recording {p}: no such file")
    return subprocess.Popen([*rerun_cli(), str(p)], stdin=subprocess.DEVNULL)


@dataclass
class WebViewer:
    """A running ``rerun --serve-web`` on loopback (from :func:`serve_web`).

    ``url``: the page that opens the recording (``http://127.0.0.1:<port>?url=...``; add
    ``&renderer=webgl`` for a browser without WebGPU); ``http_addr`` and ``grpc_addr``
    (``host:port``) are where it listens; ``process`` is the rerun process.
    """

    url: str
    http_addr: str
    grpc_addr: str
    process: subprocess.Popen[str]
    log_lines: list[str] = field(default_factory=list)
    served: Path | None = None
    """The file served: the recording itself, or its optimized copy (removed by :meth:`stop`)."""
    _tmp: tempfile.TemporaryDirectory[str] | None = None

    def stop(self, timeout_s: float = 5.0) -> None:
        """Terminate the server and the processes it started (its own process group:
        ``.venv/bin/rerun`` is a Python launcher that runs the rerun binary as a child):
        SIGTERM, then SIGKILL after ``timeout_s``; remove the optimized copy; idempotent."""
        _stop_group(self.process, timeout_s)
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def __enter__(self) -> WebViewer:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()


def _stop_group(proc: subprocess.Popen[str], timeout_s: float) -> None:
    """SIGTERM the process group led by ``proc`` (started with ``start_new_session``), wait,
    then SIGKILL what is left."""
    if proc.poll() is None or _group_alive(proc.pid):
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, signal.SIGTERM)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout_s)
        deadline = time.monotonic() + timeout_s
        while _group_alive(proc.pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        if _group_alive(proc.pid):
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(proc.pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout_s)


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except (ProcessLookupError, PermissionError):
        return False
    return True


def optimized_copy(path: Path, out_dir: Path, timeout_s: float = OPTIMIZE_TIMEOUT_S) -> Path:
    """``rerun rrd optimize --profile live``: the recording with its chunks compacted (the
    recorder writes one chunk per entity per telemetry batch, ~100 a second; a viewer
    ingests a few per frame, and a software-rendered frame is slow), blueprint and rows
    unchanged. Raises ``RuntimeError`` with rerun's output if it fails."""
    out = out_dir / path.name
    res = subprocess.run(
        [*rerun_cli(), "rrd", "optimize", "--profile", "live", str(path), "-o", str(out)],
        stdin=subprocess.DEVNULL,
        capture_output=True,
        text=True,
        timeout=timeout_s,
        check=False,
    )
    if res.returncode != 0 or not out.is_file():
        tail = _ANSI.sub("", res.stderr or res.stdout).strip().splitlines()[-1:] or ["no output"]
        raise RuntimeError(f"rerun rrd optimize {path.name} failed: {tail[0]}")
    return out


def serve_web(
    path: str | os.PathLike[str], *, web_port: int = 0, grpc_port: int = 0, optimize: bool = True
) -> WebViewer:
    """Serve ``path`` in rerun's web viewer on 127.0.0.1 and return once it listens.

    Ports 0 (the default) let the OS pick free ones. ``optimize``: serve a copy with its
    chunks compacted (:func:`optimized_copy`, a temporary file removed by
    :meth:`WebViewer.stop`); a file that cannot be optimized (a torn tail) is served as it
    is. Raises ``FileNotFoundError`` for a missing file and ``RuntimeError`` (with rerun's
    last output) if the server exits or does not report its addresses within
    :data:`SERVE_TIMEOUT_S`.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"recording {p}: no such file")
    tmp: tempfile.TemporaryDirectory[str] | None = None
    served = p
    if optimize:
        tmp = tempfile.TemporaryDirectory(prefix="saroa-replay-")
        try:
            served = optimized_copy(p, Path(tmp.name))
        except (OSError, RuntimeError, subprocess.SubprocessError):
            served = p
    try:
        viewer = _serve(served, web_port, grpc_port)
    except BaseException:
        if tmp is not None:
            tmp.cleanup()
        raise
    viewer.served, viewer._tmp = served, tmp
    return viewer


def _serve(p: Path, web_port: int, grpc_port: int) -> WebViewer:
    args = [
        *rerun_cli(),
        "--serve-web",
        "--bind",
        LOOPBACK,
        "--port",
        str(int(grpc_port)),
        "--web-viewer-port",
        str(int(web_port)),
        str(p),
    ]
    proc = subprocess.Popen(
        args,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        bufsize=1,
        start_new_session=True,  # a group of its own: stop() ends the binary too
    )
    lines: list[str] = []
    found: dict[str, str] = {}
    ready = threading.Event()

    def pump() -> None:
        assert proc.stdout is not None
        for raw in proc.stdout:  # keeps draining after start-up (the pipe never fills)
            line = _ANSI.sub("", raw).rstrip()
            if len(lines) < 500:
                lines.append(line)
            if m := _GRPC_LINE.search(line + " "):
                found["grpc"] = m.group(1)
            if m := _WEB_LINE.search(line):
                found["http"], found["url"] = m.group(1), m.group(2)
            if "url" in found and "grpc" in found:
                ready.set()
        ready.set()

    threading.Thread(target=pump, name="rerun-serve-web-log", daemon=True).start()
    deadline = time.monotonic() + SERVE_TIMEOUT_S
    while not ready.wait(0.1):
        if time.monotonic() > deadline:
            break
    if "url" not in found or "grpc" not in found:
        _stop_group(proc, 5.0)
        tail = " | ".join(lines[-5:]) or "no output"
        raise RuntimeError(f"rerun --serve-web did not start on {LOOPBACK}: {tail}")
    http_addr = found["http"].removeprefix("http://").rstrip("/")
    return WebViewer(found["url"], http_addr, found["grpc"], proc, lines)
