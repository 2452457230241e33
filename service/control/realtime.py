"""Real-time policy for the control process: SCHED_FIFO, mlockall, the garbage collector.

:func:`apply_realtime` is called once, in the control process's main thread, after its
imports and before any of its threads start (Linux threads inherit the policy of the
thread that creates them, so every thread of the process runs SCHED_FIFO: with the GIL, a
thread at normal priority that holds it could otherwise be preempted by every CPU-bound
process of the machine while the SYNC thread waits for it). The threads that serve the
service (command connections, their accept loop, the segment finisher) then step one FIFO
level down (:func:`demote_service_thread`): still above every normal process, but below
the SYNC, receive, quick-stop, link-watchdog and servo threads when they want the same CPU.

What it does, each step reported in the :class:`RealtimeStatus` it returns:

1. ``sys.setswitchinterval(0.0005)``: a thread waiting for the GIL gets it within 0.5 ms.
2. ``gc.freeze()`` then ``gc.disable()``: the start-up heap is never scanned again, and no
   automatic collection can pause a cycle; the finisher collects the young generations
   between segments (:mod:`service.control.core`).
3. ``sched_setscheduler(0, SCHED_FIFO, priority)`` when asked (root, or CAP_SYS_NICE; the
   kernel's RT throttling, ``sched_rt_runtime_us`` 950000 of 1000000, keeps 5 % for
   everything else). **Fallback**: when it is refused (not root, a container without the
   capability, not Linux), the process stays SCHED_OTHER and tries ``nice -10``, then
   runs at nice 0; ``fallback_reason`` says what was refused. Nothing else changes: the
   loop runs, its figures are simply worse under load (``benchmarks/control_loop.py``).
4. ``mlockall(MCL_CURRENT | MCL_FUTURE)``: no page fault on the hot path. Refused without
   ``CAP_IPC_LOCK`` or past ``RLIMIT_MEMLOCK``: reported, not fatal.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import functools
import gc
import os
import sys

from service.control.interface import RealtimeStatus

SWITCH_INTERVAL_S = 0.0005
MCL_CURRENT, MCL_FUTURE = 1, 2
FALLBACK_NICE = -10
GC_POLICY = (
    "frozen at start-up; automatic collection off; young generations collected between segments"
)


@functools.cache
def _libc() -> ctypes.CDLL | None:
    """The C library, looked up once (``find_library`` runs ``ldconfig``, a subprocess)."""
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        return ctypes.CDLL(name, use_errno=True)
    except OSError:
        return None


def _mlockall() -> str:
    """'' on success, else the reason."""
    libc = _libc()
    if libc is None:
        return "mlockall: libc not found"
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        err = ctypes.get_errno()
        return f"mlockall: {os.strerror(err)} (errno {err})"
    return ""


def apply_realtime(*, requested: bool, priority: int = 20) -> RealtimeStatus:
    """Apply the policy (see the module docstring); never raises."""
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    gc.freeze()
    gc.disable()
    asked = f"SCHED_FIFO {priority} + mlockall" if requested else "none (realtime off)"
    if not requested:
        return RealtimeStatus(
            "SCHED_OTHER",
            os.nice(0) if hasattr(os, "nice") else 0,
            False,
            GC_POLICY,
            asked,
            "real-time priority not requested",
            sys.getswitchinterval(),
        )
    reasons: list[str] = []
    policy, prio = "SCHED_OTHER", 0
    if hasattr(os, "sched_setscheduler") and hasattr(os, "SCHED_FIFO"):
        try:
            lo = os.sched_get_priority_min(os.SCHED_FIFO)
            hi = os.sched_get_priority_max(os.SCHED_FIFO)
            prio = min(max(priority, lo), hi)
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
            policy = "SCHED_FIFO"
        except OSError as exc:
            reasons.append(f"sched_setscheduler SCHED_FIFO {priority}: {exc}")
    else:
        reasons.append("no SCHED_FIFO on this OS")
    if policy != "SCHED_FIFO":
        try:
            prio = os.nice(FALLBACK_NICE - os.nice(0))
        except OSError as exc:
            reasons.append(f"nice {FALLBACK_NICE}: {exc}")
            prio = os.nice(0)
        reasons.append(f"running SCHED_OTHER nice {prio}")
    why = _mlockall()
    if why:
        reasons.append(why)
    return RealtimeStatus(
        policy,
        prio,
        not why,
        GC_POLICY,
        asked,
        "; ".join(reasons),
        sys.getswitchinterval(),
    )


def current_policy() -> tuple[str, int]:
    """(policy name, priority) of the calling thread, as the kernel reports it."""
    if not hasattr(os, "sched_getscheduler"):
        return "unknown", 0
    pol = os.sched_getscheduler(0)
    names = {getattr(os, n): n for n in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR") if hasattr(os, n)}
    return names.get(pol, str(pol)), os.sched_getparam(0).sched_priority


#: FIFO levels the threads that serve the service run below the loop's priority: command
#: connections and their accept loop (decoding a trajectory of thousands of samples), the
#: segment finisher (its report and the young-generation collection). The SYNC, receive,
#: quick-stop, link-watchdog and servo threads keep the loop's priority. With one CPU for
#: both, the kernel then runs the SYNC thread first; the GIL is still shared, and the
#: switch interval (0.5 ms) bounds how long a demoted thread can keep it from the loop.
SERVICE_THREAD_DEMOTION = 1


def name_native_thread(name: str) -> None:
    """Give the calling thread its kernel name (``comm``, 15 bytes), as ``ps -L``, ``perf``
    and ``/proc/PID/task/TID/comm`` show it. Linux only; elsewhere, and on failure, nothing."""
    libc = _libc()
    if libc is None:
        return
    with contextlib.suppress(AttributeError):  # no prctl outside Linux
        libc.prctl(15, name.encode()[:15], 0, 0, 0)  # PR_SET_NAME


def demote_service_thread(loop: RealtimeStatus) -> str:
    """Run the calling thread ``SERVICE_THREAD_DEMOTION`` FIFO levels below the loop's
    priority (``loop``: what :func:`apply_realtime` put in force), and name it natively
    after its Python name. Idempotent (a thread created by a demoted one stays at the same
    level). Does nothing to the policy when the loop does not run SCHED_FIFO. Returns what
    it did, for the log; never raises."""
    import threading

    name_native_thread(threading.current_thread().name)
    if loop.policy != "SCHED_FIFO" or not hasattr(os, "sched_setscheduler"):
        return f"{loop.policy}: unchanged"
    target = max(1, loop.priority - SERVICE_THREAD_DEMOTION)
    try:
        if current_policy() != ("SCHED_FIFO", target):
            # Linux: pid 0 is the calling thread, not the whole process
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(target))
    except OSError as exc:
        return f"SCHED_FIFO {target} refused: {exc}"
    return f"SCHED_FIFO {target}"
