"""The ``saroa serve`` process: quiet logging, one lock per data folder, a bounded exit.

- **Logging.** One line per record on stderr, ``TIME LEVEL NAME: MESSAGE``
  (:data:`LOG_FORMAT`). The ``saroa`` loggers (``saroa.service`` for requests and operation
  outcomes) log at INFO; the libraries (canopen's SDO chatter, python-can, zenoh) at
  WARNING.
- **One service per data folder.** The lock (``DATA/serve.lock``, and one beside the
  journal if it lives elsewhere) is taken before anything starts; a second ``serve`` on
  the same folder prints one line naming the holder's pid and exits 1 at once.
- **SIGTERM / SIGINT exit within :data:`EXIT_DEADLINE_S`** in every phase. During start-up
  (drives not yet enabled) the signals keep their default action: the kernel ends the
  process at once. Once serving, the main thread waits for a signal, then stops the
  service (a controlled stop of any motion first); a faulthandler watchdog, which needs no
  GIL, ends the process if the stop outruns the deadline. The planning processes get
  :data:`PLANNER_GRACE_S`, then are ended (they hold only roadmap caches). If start-up or
  the stop has not finished by the deadline (a slow bus, a stuck thread), the process exits
  with :data:`EXIT_FORCED`; the drives then quick-stop on their own when SYNC and the host
  heartbeat stop.
"""

from __future__ import annotations

import faulthandler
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
#: How long the stop may wait for the planning processes before they are ended.
PLANNER_GRACE_S = 0.5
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
    """The lock file of the journal's owner: ``DATA/serve.lock`` when the journal lives in
    the data folder (the default), else beside the journal (recordings are named uniquely
    and need none)."""
    data = settings.data_dir.resolve()
    journal = settings.journal_path.resolve()
    if journal.is_relative_to(data):
        return [settings.data_dir / "serve.lock"]
    return [settings.journal_path.parent / "serve.lock"]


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
            # a backstop that needs no GIL: dump every thread's stack and _exit(1)
            faulthandler.dump_traceback_later(EXIT_DEADLINE_S + 0.2, exit=True)
            LOG.info("signal %d: controlled stop", signum)
        signalled.set()

    # during start-up a signal ends the process at once, in the kernel: the drives are not
    # enabled yet, and a Python handler could wait on a start-up thread holding the GIL
    old = {s: signal.signal(s, signal.SIG_DFL) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        with ExitStack() as stack:
            try:
                for p in lock_paths(settings):
                    stack.enter_context(acquire_lock(p))
            except DataFolderLocked as exc:
                print(f"error: {exc}", file=sys.stderr)
                return EXIT_LOCKED
            return _run(settings, signalled, signal_at, out, on_signal)
    finally:
        faulthandler.cancel_dump_traceback_later()
        for s, h in old.items():
            signal.signal(s, h)


def _run(
    settings: ServiceSettings,
    signalled: threading.Event,
    signal_at: list[float],
    out: IO[str],
    on_signal: Any,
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
    started.wait()
    for s in (signal.SIGTERM, signal.SIGINT):
        signal.signal(s, on_signal)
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
    if not done.wait(min(PLANNER_GRACE_S, max(0.0, deadline - time.monotonic()))):
        # the planning processes hold only caches (roadmaps): a build under way must not
        # hold the exit up (the pool's shutdown waits for it)
        for child in multiprocessing.active_children():
            child.kill()
    if not done.wait(max(0.0, deadline - time.monotonic())):
        _force_exit("still starting" if not started.is_set() else "the stop did not finish")
    LOG.info("stopped")
    return EXIT_OK
