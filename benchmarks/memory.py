"""Memory over many operations (issue 9, finding 6): service and planning-process RSS.

Run: ``nice -n 10 .venv/bin/python -m benchmarks.memory`` (about 6-10 minutes on the shared
2-core machine; ``--ops`` and ``--seeds`` shorten it). Starts a real :class:`SaroaService`
in this process (simulated arm on the virtual bus, zenoh peer on a free loopback port,
multicast off, recordings and journal in a temporary folder, the defaults otherwise) and a
:class:`SaroaClient` in the same script, then:

1. **operations**: ``--ops`` (200) plan + execute pairs of a short move (about 10 mm, back and
   forth next to the home pose), all on seed 0;
2. **seeds**: ``--seeds`` (200) plans with distinct seeds 1..N, each a new roadmap in the
   planning process.

Each phase is the other's peer in the same run: the seeds phase leaves the service's
per-operation state alone, the operations phase the planning process's cache. It prints the
RSS (``/proc/<pid>/status`` VmRSS) of the service process (this one: the service, the
simulated drives and the client) and of the planning process every ``--every`` steps, and
the growth from step 20 to the end against the target: flat within 10 MB after the first
20 (``target met`` / ``TARGET MISSED``; the exit code stays 0: a benchmark reports).

``--tracemalloc``: also trace this process's allocations once it has started (12 frames;
slower, so more host stalls) and print the 15 tracebacks that grew most between operation
20 and the end (what the service keeps per operation: file:line of each allocation site).
"""

from __future__ import annotations

import argparse
import os
import socket
import tempfile
import time
import tracemalloc
from dataclasses import dataclass, field
from pathlib import Path

from planning.timing import preload
from service import api
from service.client import SaroaClient, ServiceError
from service.server import SaroaService
from service.settings import load_settings

MOVES_MM = {
    "short": ((810.0, 0.0, -360.0), (802.0, 6.0, -362.0)),
    "far": ((810.0, 0.0, -360.0), (700.0, 87.0, -400.0)),
}
"""The moves, back and forth: ``short`` (the default) from the service's home tip
(``server.HOME_TIP_MM``) to a point 10 mm away (about 1 s); ``far`` to the bladder scene's
far goal (about 10 s: what a recording of a long operation holds)."""

TARGET_MB = 10.0
"""Allowed growth after the first :data:`WARMUP` steps (issue 9)."""

WARMUP = 20

RETRIES = 3
"""Attempts after the first for an operation that a host stall stopped."""

TRACE_FRAMES = 12
"""Frames kept per allocation with ``--tracemalloc``."""

FEEDBACK_TIMEOUT_S = 0.15
"""The drives' feedback watchdog for this benchmark, s (the default is 0.05 s). It measures
memory, not timing: on the shared 2-core machine a 50 ms host stall stops most moves, and
the user-mode Linux rig widens it the same way. Late cycles still stop moves (retried)."""


def free_port() -> int:
    """A free loopback TCP port."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def rss_mb(pid: int) -> float:
    """Resident set size of ``pid``, MB (MiB), from ``/proc``."""
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"no VmRSS for pid {pid}")


def planning_pid(svc: SaroaService) -> int:
    """The planning process's pid (the service's one worker process)."""
    assert svc.worker is not None
    procs = svc.worker._pool._processes  # the pool's own table; no public accessor
    if not procs:
        raise RuntimeError("the planning process is not running")
    return int(next(iter(procs)))


@dataclass
class Series:
    """RSS samples of one phase: (step, service MB, planning MB)."""

    name: str
    rows: list[tuple[int, float, float]] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)
    """Attempts that did not succeed (host stalls on the shared machine stop moves)."""
    gave_up: int = 0
    """Steps that did not succeed in :data:`RETRIES` + 1 attempts."""

    def growth(self, column: int) -> float:
        """MB from the sample at step :data:`WARMUP` (or the first) to the last."""
        base = next((r for r in self.rows if r[0] >= WARMUP), self.rows[0])
        return self.rows[-1][column] - base[column]

    def per_step_kb(self, column: int) -> float:
        base = next((r for r in self.rows if r[0] >= WARMUP), self.rows[0])
        steps = max(self.rows[-1][0] - base[0], 1)
        return 1024.0 * self.growth(column) / steps


def _ready(c: SaroaClient) -> None:
    """ENABLED and reset; after a host stall stopped the arm: reset, or realign and reset."""
    state = c.state()
    if state.operating_state == "DISABLED":
        c.command("enable")
        state = c.state()
    if state.operating_state == "FAULT" and not c.command("reset").ok:
        c.recover_and_wait()  # a quick stop left the axis off the port: realign first
        if c.state().operating_state == "FAULT":
            c.command("reset")
    if c.state().operating_state != "ENABLED":
        raise RuntimeError(f"cannot get the arm ENABLED: {c.state().reason}")


def _operation(c: SaroaClient, goal: tuple[float, float, float]) -> str | None:
    """One plan + execute to ``goal`` from the measured state; None if it succeeded, else
    why not."""
    try:
        _ready(c)
        plan = c.plan(api.PlanRequest(goal=api.TipTarget(tip_mm=goal)))
        if plan.status != "success" or plan.plan_id is None:
            return f"plan {plan.status}: {plan.reason}"
        resp, final = c.execute_and_wait(api.ExecuteRequest(plan_id=plan.plan_id))
    except (ServiceError, RuntimeError) as exc:
        return str(exc)
    if final is None or final.result != "succeeded":
        return f"{final.result if final else 'rejected'}: {final.reason if final else resp.reason}"
    return None


def run_operations(
    c: SaroaClient,
    svc: SaroaService,
    n: int,
    every: int,
    trace: bool,
    tips: tuple[tuple[float, float, float], ...],
) -> tuple[Series, tracemalloc.Snapshot | None, tracemalloc.Snapshot | None]:
    """``n`` plan + execute pairs between ``tips``; RSS every ``every``."""
    out = Series("operations (plan + execute, seed 0)")
    pid = planning_pid(svc)
    first: tracemalloc.Snapshot | None = None
    for i in range(1, n + 1):
        goal = tips[i % 2]
        for attempt in range(RETRIES + 1):  # a host stall may stop a move: try it again
            why = _operation(c, goal)
            if why is None:
                break
            out.failures.append(f"op {i} (attempt {attempt + 1}): {why}")
        else:
            out.gave_up += 1
        if trace and i == WARMUP:
            first = tracemalloc.take_snapshot()
        if i == 1 or i % every == 0 or i == n:
            out.rows.append((i, rss_mb(os.getpid()), rss_mb(pid)))
            print(
                f"  {i:4d}  service {out.rows[-1][1]:7.1f} MB  planning {out.rows[-1][2]:7.1f} MB",
                flush=True,
            )
    last = tracemalloc.take_snapshot() if trace else None
    return out, first, last


def run_seeds(
    c: SaroaClient,
    svc: SaroaService,
    n: int,
    every: int,
    tips: tuple[tuple[float, float, float], ...],
) -> Series:
    """``n`` plans with distinct seeds 1..n (each a new roadmap); RSS every ``every``."""
    out = Series(f"seeds (plan only, seeds 1..{n})")
    pid = planning_pid(svc)
    for s in range(1, n + 1):
        goal = tips[s % 2]
        start = api.TipTarget(tip_mm=tips[(s + 1) % 2])  # not the arm: no stall matters
        try:
            plan = c.plan(api.PlanRequest(start=start, goal=api.TipTarget(tip_mm=goal), seed=s))
            if plan.status != "success":
                out.failures.append(f"seed {s}: {plan.status}: {plan.reason}")
        except ServiceError as exc:
            out.failures.append(f"seed {s}: {exc}")
        if s == 1 or s % every == 0 or s == n:
            out.rows.append((s, rss_mb(os.getpid()), rss_mb(pid)))
            print(
                f"  {s:4d}  service {out.rows[-1][1]:7.1f} MB  planning {out.rows[-1][2]:7.1f} MB",
                flush=True,
            )
    return out


def report(series: Series) -> None:
    """The growth of both processes after :data:`WARMUP` steps, against :data:`TARGET_MB`."""
    print(f"== {series.name}")
    if not series.rows:
        print("  (not run)")
        return
    for column, label in ((1, "service process"), (2, "planning process")):
        g = series.growth(column)
        verdict = "target met" if abs(g) <= TARGET_MB else "TARGET MISSED"
        print(
            f"  {label:17s} {series.rows[0][column]:7.1f} MB at step {series.rows[0][0]}, "
            f"{series.rows[-1][column]:7.1f} MB at step {series.rows[-1][0]}: "
            f"{g:+6.1f} MB after step {WARMUP} ({series.per_step_kb(column):+7.1f} kB/step; "
            f"{verdict}: within {TARGET_MB:.0f} MB)"
        )
    if series.failures:
        print(
            f"  {len(series.failures)} attempt(s) did not succeed (host stalls under load; "
            f"{series.gave_up} step(s) never did), e.g.:"
        )
        for f in series.failures[:3]:
            print(f"    {f[:160]}")


def top_growth(first: tracemalloc.Snapshot, last: tracemalloc.Snapshot, n: int = 15) -> None:
    """The ``n`` allocation tracebacks that grew most (this process)."""
    keep = [
        tracemalloc.Filter(False, tracemalloc.__file__),
        tracemalloc.Filter(False, "<frozen importlib._bootstrap>"),
    ]
    stats = last.filter_traces(keep).compare_to(first.filter_traces(keep), "traceback")
    print(f"== tracemalloc: the {n} allocation sites that grew most after operation {WARMUP}")
    for st in stats[:n]:
        print(f"  {st.size_diff / 1024:+9.1f} kB in {st.count_diff:+6d} blocks")
        frames = [fr for fr in st.traceback if "/site-packages/" not in fr.filename][-6:]
        for fr in reversed(frames or list(st.traceback)[-3:]):
            print(f"      {os.path.relpath(fr.filename)}:{fr.lineno}")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ops", type=int, default=200, help="plan + execute pairs")
    ap.add_argument("--seeds", type=int, default=200, help="distinct seeds to plan with")
    ap.add_argument("--every", type=int, default=20, help="print RSS every this many steps")
    ap.add_argument("--move", choices=sorted(MOVES_MM), default="short", help="which move")
    ap.add_argument(
        "--rate", type=float, default=None, help="control rate, Hz (default: the service's)"
    )
    ap.add_argument("--tracemalloc", action="store_true", help="trace allocations (slower)")
    args = ap.parse_args(argv)
    preload()
    d = Path(tempfile.mkdtemp(prefix="saroa-memory-"))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = load_settings(
        listen=endpoint,
        recordings_dir=d / "recordings",
        journal_path=d / "journal.jsonl",
        bus={"feedback_timeout_s": FEEDBACK_TIMEOUT_S},
        rate_hz=args.rate,
    )
    tips = MOVES_MM[args.move]
    svc = SaroaService(settings)
    svc.start()
    try:
        assert svc.worker is not None
        svc.worker.wait_ready()
        if args.tracemalloc:  # after start-up: the drives' SDO set-up has timeouts
            tracemalloc.start(TRACE_FRAMES)
        with SaroaClient(endpoint, timeout_s=60.0) as c:
            t0 = time.monotonic()
            print(
                f"== RSS over {args.ops} operations (the {args.move} move, back and forth, "
                f"at {settings.rate_hz:.0f} Hz)"
            )
            ops, first, last = run_operations(c, svc, args.ops, args.every, args.tracemalloc, tips)
            t1 = time.monotonic()
            print(f"== RSS over {args.seeds} distinct seeds")
            seeds = run_seeds(c, svc, args.seeds, args.every, tips)
            t2 = time.monotonic()
        report(ops)
        report(seeds)
        print(f"  (operations {t1 - t0:.0f} s, seeds {t2 - t1:.0f} s; recordings in {d})")
        if first is not None and last is not None:
            top_growth(first, last)
    finally:
        svc.stop("benchmark done")


if __name__ == "__main__":
    main()
