"""The ``saroa serve`` process: quiet logging, one lock per data folder, a bounded exit.

- **Logging.** One line per record on stderr, ``TIME LEVEL NAME: MESSAGE``
  (:data:`LOG_FORMAT`). The ``saroa`` loggers (``saroa.service`` for requests and operation
  outcomes) log at INFO; the libraries (canopen's SDO chatter, python-can, zenoh) at
  WARNING.
- **One service per data folder.** The lock (``DATA/serve.lock``, and one beside the
  journal if it lives elsewhere) is taken before anything starts; a second ``serve`` on
  the same folder prints one line naming the holder's pid and exits 1 at once.
- **SIGTERM / SIGINT exit within :data:`EXIT_DEADLINE_S`** in every phase: the service
  starts in a thread, the main thread waits for a signal, then stops the service (a
  controlled stop of any motion first). If start-up or the stop has not finished by the
  deadline (a roadmap build in the planning process, a slow bus), the planning processes
  are terminated and the process exits with :data:`EXIT_FORCED`; the drives then
  quick-stop on their own when SYNC and the host heartbeat stop.
"""

from __future__ import annotations

import fcntl
import json
import logging
import multiprocessing
import os
import signal
import sys
import threading
import time
from contextlib import ExitStack
from pathlib import Path
from typing import IO, Any

from service.settings import ServiceSettings

LOG = logging.getLogger("saroa.serve")
LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"
#: Loggers that stay at INFO; everything else logs WARNING and above.
QUIET_EXCEPT = ("saroa",)
#: From the signal to the process's exit, at most (docker-compose's grace period is larger).
EXIT_DEADLINE_S = 1.8
EXIT_OK = 0
EXIT_LOCKED = 1
EXIT_FORCED = 1


def setup_logging(level: int = logging.INFO) -> None:
    """Quiet libraries, the ``saroa`` loggers at ``level``, one line per record."""
    logging.basicConfig(level=logging.WARNING, format=LOG_FORMAT, force=True)
    for name in QUIET_EXCEPT:
        logging.getLogger(name).setLevel(level)


class DataFolderLocked(RuntimeError):
    """Another ``saroa serve`` holds the data folder."""


def lock_paths(settings: ServiceSettings) -> list[Path]:
    """The lock files: the data folder's, and the journal folder's if it is elsewhere."""
    paths = [settings.data_dir / "serve.lock"]
    journal_dir = settings.journal_path.parent
    if journal_dir.resolve() != settings.data_dir.resolve():
        paths.append(journal_dir / "serve.lock")
    return paths


def acquire_lock(path: Path) -> IO[str]:
    """An exclusive, non-blocking lock on ``path`` (kept while the file stays open)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    f = path.open("a+")
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        holder = f.read().strip() or "unknown"
        f.close()
        raise DataFolderLocked(
            f"another saroa serve (pid {holder}) is using {path.parent} (lock {path}); "
            "stop it, or give this one its own --data-dir"
        ) from None
    f.seek(0)
    f.truncate()
    f.write(f"{os.getpid()}\n")
    f.flush()
    return f


def _force_exit(reason: str) -> None:
    """The deadline passed: terminate the planning processes and leave now."""
    LOG.error("exit without a complete stop after %.1f s: %s", EXIT_DEADLINE_S, reason)
    for child in multiprocessing.active_children():
        child.kill()
    logging.shutdown()
    os._exit(EXIT_FORCED)


def serve(settings: ServiceSettings, *, out: IO[str] | None = None) -> int:
    """Run ``saroa serve`` until SIGTERM/SIGINT; returns the exit code."""
    out = out or sys.stdout
    signalled = threading.Event()
    signal_at: list[float] = []

    def on_signal(signum: int, frame: object) -> None:
        del frame
        if not signalled.is_set():
            signal_at.append(time.monotonic())
            LOG.info("signal %d: controlled stop", signum)
        signalled.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        with ExitStack() as stack:
            try:
                for p in lock_paths(settings):
                    stack.enter_context(acquire_lock(p))
            except DataFolderLocked as exc:
                print(f"error: {exc}", file=sys.stderr)
                return EXIT_LOCKED
            return _run(settings, signalled, signal_at, out)
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _run(
    settings: ServiceSettings, signalled: threading.Event, signal_at: list[float], out: IO[str]
) -> int:
    from service.server import SaroaService

    svc: Any = None
    failure: list[BaseException] = []
    started = threading.Event()

    def start() -> None:
        nonlocal svc
        try:
            svc = SaroaService(settings)
            svc.start()
        except BaseException as exc:
            failure.append(exc)
        finally:
            started.set()

    threading.Thread(target=start, name="saroa-start", daemon=True).start()
    while not (started.is_set() or signalled.is_set()):
        started.wait(0.1)
    if failure:
        LOG.error("start-up failed: %s", failure[0])
        print(f"error: start-up failed: {failure[0]}", file=sys.stderr)
        _stop_within(svc, signal_at or [time.monotonic()], started)
        return 1
    if not signalled.is_set():
        print(
            json.dumps(
                {
                    "serving": settings.listen if settings.mode == "peer" else settings.connect,
                    "key_prefix": settings.key_prefix,
                    "data_dir": str(settings.data_dir),
                }
            ),
            file=out,
            flush=True,
        )
        LOG.info(
            "serving %s on %s (data %s)",
            settings.key_prefix,
            settings.listen if settings.mode == "peer" else ", ".join(settings.connect),
            settings.data_dir,
        )
        while not signalled.wait(0.5):
            pass
    return _stop_within(svc, signal_at, started)


def _stop_within(svc: Any, signal_at: list[float], started: threading.Event) -> int:
    deadline = signal_at[0] + EXIT_DEADLINE_S
    done = threading.Event()

    def stop() -> None:
        try:
            if started.wait(max(0.0, deadline - time.monotonic())) and svc is not None:
                svc.stop("signal")
        finally:
            done.set()

    threading.Thread(target=stop, name="saroa-stop", daemon=True).start()
    if not done.wait(max(0.0, deadline - time.monotonic())):
        _force_exit("still starting" if not started.is_set() else "the stop did not finish")
    LOG.info("stopped")
    return EXIT_OK
