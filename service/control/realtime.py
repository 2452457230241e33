"""Real-time policy for the control process: SCHED_FIFO, mlockall, the garbage collector.

:func:`apply_realtime` is called once, in the control process's main thread, after its
imports and before any of its threads start (Linux threads inherit the policy of the
thread that creates them, so the SYNC, receive, command and quick-stop threads all run at
the same FIFO priority: with the GIL, a thread at normal priority that holds it could
otherwise be preempted by every CPU-bound process of the machine while the SYNC thread
waits for it).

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

import ctypes
import ctypes.util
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


def _mlockall() -> str:
    """'' on success, else the reason."""
    name = ctypes.util.find_library("c")
    if name is None:
        return "mlockall: libc not found"
    libc = ctypes.CDLL(name, use_errno=True)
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
