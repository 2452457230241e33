"""The planning process: its priority against the service and the control process."""

from __future__ import annotations

import os
from pathlib import Path

from service.plan_worker import PLANNING_NICE, PlanWorker


def _nice(pid: int) -> int:
    stat = Path(f"/proc/{pid}/stat").read_text()
    return int(stat[stat.rindex(")") + 2 :].split()[16])  # field 19 of proc(5): nice


def test_the_planning_process_runs_at_nice_5_not_19() -> None:
    """At nice 19 a 16 MiB payload flood on the service's edge starved the planner (an
    execute's plan unanswered for over 60 s); the control loop, SCHED_FIFO in its own process,
    needs no planner that polite."""
    w = PlanWorker()
    try:
        assert w.wait_ready(120.0)
        pids = list(w._pool._processes)
        assert len(pids) == 1 and pids[0] != os.getpid()
        assert _nice(pids[0]) == PLANNING_NICE == 5
    finally:
        w.close()


def test_close_does_not_wait_for_the_running_job() -> None:
    """``saroa serve``'s stop closed the planning process by waiting for its running job (a
    warm-up, a roadmap build): SIGTERM right after start-up hit the 1.8 s exit backstop."""
    import time

    w = PlanWorker()
    assert w.wait_ready(120.0)
    (proc,) = list(w._pool._processes.values())
    w._pool.submit(time.sleep, 30.0)  # a job that would hold it for 30 s
    time.sleep(0.5)
    t0 = time.monotonic()
    w.close()
    assert time.monotonic() - t0 < 4.0
    # gone (the pool's own thread may be the one that reaps it, so poll its exit code)
    t_end = time.monotonic() + 3.0
    while proc.exitcode is None and time.monotonic() < t_end:
        time.sleep(0.05)
    assert proc.exitcode is not None
    w.close()  # idempotent
