"""Control-loop timing: the control process against a bare timer measured in the same run.

Run: ``nice -n 10 .venv/bin/python -m benchmarks.control_loop [--rates 250,500]
[--conditions quiet,cpu,record,flood] [--duration-s 8]``.

For each rate and condition two things run **at the same time**:

* the product's loop: the control process (``service.control``, at its real-time policy)
  streaming to the simulated arm in its own process, a move there and back; its period error
  is ``|t[k+1] - t[k] - T|`` over the segment cycles' start times (telemetry ``t_s``);
* its peer, a **bare timer**: a process of its own, at the same scheduling policy and
  priority as the control process, running the same absolute-deadline loop as the SYNC
  thread (``threading.Event.wait`` to the next deadline, missed cycles skipped) and nothing
  else. It is what the machine allows a Python timer at that priority, at that moment.

Conditions: ``quiet`` (nothing added), ``cpu`` (two CPU-bound Python processes at normal
priority beside it), ``record`` (this process drains the telemetry ring and records it as
the service's recorder does: FK, pivot error and exact clearance per slot, rerun
``log_cycle``), ``flood`` (``saroa serve`` in a process of its own, a plan flood and 16 MiB
payloads sent to ``saroa/arm1/plan`` while it executes moves; the loop's figures are the
operation's final ``period_jitter_s``, from whichever loop the service runs).

``saroa run --rate R`` rows: ``saroa run``'s own report (``period_jitter_s``) beside the
bare timer, quiet and under ``cpu``: the issue's acceptance is p99 within 1.3x of the bare
timer's.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
HOME_TIP_MM = np.array([810.0, 0.0, -360.0])
AWAY_TIP_MM = np.array([760.0, 50.0, -345.0])
RT_PRIORITY = 20


@dataclass
class Figures:
    """Period error, s: p50, p99, max, and cycles later than half a period."""

    p50: float
    p99: float
    max: float
    late: int
    n: int

    @classmethod
    def of(
        cls, t_s: FloatArray, period_s: float, *, splits: NDArray[np.bool_] | None = None
    ) -> Figures:
        d = np.diff(t_s)
        if splits is not None:
            d = d[~splits[1:]]
        err = np.abs(d - period_s)
        if err.size == 0:
            return cls(float("nan"), float("nan"), float("nan"), 0, 0)
        return cls(
            float(np.percentile(err, 50)),
            float(np.percentile(err, 99)),
            float(err.max()),
            int(np.sum(d - period_s > 0.5 * period_s)),
            int(err.size),
        )

    def cells(self) -> str:
        return f"{self.p50 * 1e3:7.3f} {self.p99 * 1e3:7.3f} {self.max * 1e3:8.3f} {self.late:5d}"


# ---------------------------------------------------------------------------- the bare timer
def bare_timer(rate_hz: float, duration_s: float) -> Figures:
    """The SYNC thread's loop with nothing in it (``ThreadSyncSource._run``)."""
    period = 1.0 / rate_hz
    stop = threading.Event()
    times: list[float] = []

    def loop() -> None:
        next_t = time.perf_counter()
        t_end = next_t + duration_s
        while next_t < t_end:
            times.append(time.monotonic())
            next_t += period
            delay = next_t - time.perf_counter()
            if delay < -period:
                next_t = time.perf_counter()
            elif delay > 0:
                stop.wait(delay)

    th = threading.Thread(target=loop)
    th.start()
    th.join()
    return Figures.of(np.asarray(times), period)


def _rt_prefix() -> list[str]:
    chrt = shutil.which("chrt")
    if chrt is None or os.geteuid() != 0:
        return []
    return [chrt, "-f", str(RT_PRIORITY)]


@contextlib.contextmanager
def bare_timer_process(rate_hz: float, duration_s: float) -> Iterator[dict[str, Any]]:
    """The bare timer in its own process at the control process's policy, running while the
    ``with`` body runs; the figures land in the yielded dict at exit. It imports at normal
    priority and takes SCHED_FIFO itself after: started under ``chrt -f``, its 1 s of
    imports at the loop's priority stalled the measured loop 30-42 ms in every run (this
    VM's scheduler packs runnable tasks onto one vCPU), so the peer measured itself."""
    out: dict[str, Any] = {}
    p = subprocess.Popen(
        [sys.executable, "-m", "benchmarks.control_loop", "--bare", str(rate_hz),
         str(duration_s)],
        stdout=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    try:
        yield out
    finally:
        stdout, _ = p.communicate(timeout=duration_s + 60)
        out.update(json.loads(stdout.strip().splitlines()[-1]))


# ---------------------------------------------------------------------------- loads
@contextlib.contextmanager
def cpu_load(n: int = 2) -> Iterator[None]:
    """``n`` CPU-bound Python processes at normal priority."""
    ps = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]
    try:
        yield
    finally:
        for p in ps:
            p.kill()
            p.wait()


class Recorder:
    """Drains the ring and records it as the service's recorder would (in this process)."""

    def __init__(self, arm: Any, out_dir: Path) -> None:
        from safety.checks import safety_model
        from service.planning_job import PlanningContext
        from service.recording import OperationRecorder

        ctx = PlanningContext.open("bladder")
        self.model = safety_model(ctx.kin, ctx.scene)
        self.rec = OperationRecorder(out_dir, "bench")
        self.arm = arm
        self.stop = threading.Event()
        self.slots = 0
        self.t_s: list[FloatArray] = []
        self.segment_id: list[NDArray[np.str_]] = []
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        t0: float | None = None
        while not self.stop.wait(0.02):
            b = self.arm.telemetry()
            self.t_s.append(b.t_s)
            self.segment_id.append(b.segment_id)
            for i in range(len(b)):
                q = [float(v) for v in b.measured_rad[i]]
                if not all(np.isfinite(q)):
                    continue
                t0 = float(b.t_s[i]) if t0 is None else t0
                tip, wrist, d = self.model.arm.forward5(q)
                pivot = self.model.arm.pivot_error_mm(wrist, d)
                clear = min(self.model.clearance.exact(tip, pivot).values(), default=float("nan"))
                sp = b.setpoint_rad[i]
                self.rec.log_cycle(
                    float(b.t_s[i]) - t0, sp if np.all(np.isfinite(sp)) else q, q, pivot, clear
                )
                self.slots += 1

    def __enter__(self) -> Recorder:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join()
        self.rec.close()


# ---------------------------------------------------------------------------- the loop
def _move(ctx: Any, a: FloatArray, b: FloatArray, period_s: float) -> Any:
    from planning.timing import time_parameterize

    tips = a + np.linspace(0.0, 1.0, 60)[:, None] * (b - a)
    traj = time_parameterize(
        ctx.kin.ik(tips).q5d_rad, ctx.robot, ctx.kin, control_period_s=period_s
    )
    assert traj.ok, traj.reason
    return traj


def control_loop(rate_hz: float, condition: str, duration_s: float) -> tuple[Figures, Figures, str]:
    """(control process, bare timer, note) for one rate and condition."""
    from service.control.client import ProcessArmControl
    from service.control.interface import ControlConfig, EventKind, MonitorSpec, SegmentSpec
    from service.planning_job import PlanningContext

    ctx = PlanningContext.open("bladder")
    period = 1.0 / rate_hz
    there = _move(ctx, HOME_TIP_MM, AWAY_TIP_MM, period)
    back = _move(ctx, AWAY_TIP_MM, HOME_TIP_MM, period)
    qdd = np.array([lim.qdd_max_rad_s2 for lim in there.limits_used])
    d = Path(tempfile.mkdtemp(prefix="saroa-bench-"))
    arm = ProcessArmControl(
        ControlConfig(
            run_dir=str(d),
            monitor=MonitorSpec("bladder"),
            rate_hz=rate_hz,
            q0_rad=tuple(float(v) for v in there.q_rad[0]),
        )
    )
    res = arm.start()
    assert res.ok, res.reason
    t_all: list[FloatArray] = []
    notes: list[str] = []
    try:
        assert arm.enable().ok
        r = arm.reset()
        assert r.ok, r.reason
        arm.telemetry()
        loads = cpu_load() if condition == "cpu" else contextlib.nullcontext()
        recorder = Recorder(arm, d) if condition == "record" else contextlib.nullcontext()
        with loads, bare_timer_process(rate_hz, duration_s) as bare, recorder:
            t_end = time.monotonic() + duration_s
            k = 0
            while time.monotonic() < t_end - 1.0:
                traj = there if k % 2 == 0 else back
                sid = f"b{k}"
                r = arm.start_segment(SegmentSpec(sid, traj.q_rad, qdd, period, traj.qd_rad_s))
                if not r.ok:
                    notes.append(f"{sid} refused: {r.reason}"[:100])
                    break
                ev = arm.wait_event(EventKind.SEGMENT_ENDED, traj.duration_s + 10, segment_id=sid)
                assert ev is not None
                k += 1
                if condition != "record":
                    b = arm.telemetry()
                    t_all.append(b.t_s[b.segment_id == sid])
                if ev.outcome is None or ev.outcome.value != "succeeded":
                    what = ev.outcome.value if ev.outcome else None
                    notes.append(f"{sid}: {what}: {ev.reason}"[:100])
                    break
        if isinstance(recorder, Recorder):
            notes.append(f"recorded {recorder.slots} slots")
            ts, ids = np.concatenate(recorder.t_s), np.concatenate(recorder.segment_id)
            t_all = [ts[ids == f"b{i}"] for i in range(k)]
    finally:
        arm.close()
        shutil.rmtree(d, ignore_errors=True)
    if t_all:
        t = np.concatenate(t_all)
        splits = np.zeros(t.size, dtype=bool)
        off = 0
        for part in t_all:
            splits[off] = True
            off += part.size
        ours = Figures.of(t, period, splits=splits)
    else:
        ours = Figures(float("nan"), float("nan"), float("nan"), 0, 0)
    return ours, Figures(**bare), "; ".join(notes)


def saroa_run(rate_hz: float, condition: str) -> tuple[Figures, Figures, str]:
    """``saroa run --rate R`` (the scene's default move) beside the bare timer."""
    from service.planning_job import PlanningContext
    from service.run_job import run

    ctx = PlanningContext.open("bladder")
    spec = ctx.scene.export()
    s = np.asarray(spec["default_start_mm"], dtype=float)
    g = np.asarray(spec["default_goal_mm"], dtype=float)
    loads = cpu_load() if condition == "cpu" else contextlib.nullcontext()
    with loads, bare_timer_process(rate_hz, 14.0) as bare:
        data = run(ctx, s, g, rate_hz=rate_hz).data
    pj = data.get("period_jitter_s") or {}
    ours = Figures(
        float(pj.get("p50", np.nan)),
        float(pj.get("p99", np.nan)),
        float(pj.get("max", np.nan)),
        int(data.get("late_cycles") or 0),
        int((data.get("telemetry") or {}).get("cycles", 0)),
    )
    return ours, Figures(**bare), f"{data['status']}: {data['reason']}"[:80]


# ---------------------------------------------------------------------------- flood
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def flood(rate_hz: float, n_moves: int) -> tuple[Figures, Figures, str]:
    """``saroa serve`` executing moves while a plan flood and 16 MiB payloads hit it."""
    from service import api
    from service.client import SaroaClient

    d = Path(tempfile.mkdtemp(prefix="saroa-flood-"))
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    env = {
        **os.environ,
        "SAROA_RECORDINGS_DIR": str(d / "rec"),
        "SAROA_JOURNAL_PATH": str(d / "j.jsonl"),
        "SAROA_RATE_HZ": str(rate_hz),
    }
    p = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "serve", "--listen", endpoint],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        env=env,
        text=True,
    )
    stop = threading.Event()
    sent = {"plans": 0, "big": 0}
    worst: list[dict[str, float]] = []
    late = 0
    notes: list[str] = []
    try:
        assert p.stdout is not None
        p.stdout.readline()  # {"serving": ...}
        with SaroaClient(endpoint, timeout_s=60.0) as c:
            assert c.command("enable").ok
            r = c.command("reset")
            assert r.ok, r.reason

            def plans() -> None:
                body = api.PlanRequest(goal=api.TipTarget(tip_mm=(795.0, 20.0, -365.0)))
                while not stop.is_set():
                    with contextlib.suppress(Exception):
                        c.call_raw("plan", body.model_dump_json().encode(), timeout_s=5.0)
                        sent["plans"] += 1

            def big() -> None:
                blob = b"{" + b" " * (16 << 20) + b"}"
                while not stop.is_set():
                    with contextlib.suppress(Exception):
                        c.call_raw("plan", blob, timeout_s=5.0)
                        sent["big"] += 1

            threads = [threading.Thread(target=f, daemon=True) for f in (plans, big)]
            for t in threads:
                t.start()
            goals = [(700.0, 87.0, -400.0), (810.0, 0.0, -360.0)]
            with bare_timer_process(rate_hz, 12.0 * n_moves) as bare:
                for i in range(n_moves):
                    req = api.ExecuteRequest(
                        plan=api.PlanRequest(goal=api.TipTarget(tip_mm=goals[i % 2]))
                    )
                    _, final = c.execute_and_wait(req, timeout_s=120.0)
                    if final is None or final.result != "succeeded":
                        notes.append(f"move {i}: {final.result if final else None} "
                                     f"{final.reason if final else ''}"[:90])  # fmt: skip
                        c.command("reset")
                        continue
                    m = final.metrics or {}
                    worst.append(m.get("period_jitter_s", {}))
                    late += int(m.get("late_cycles", 0))
            stop.set()
    finally:
        stop.set()
        p.terminate()
        with contextlib.suppress(subprocess.TimeoutExpired):
            p.wait(30)
        if p.poll() is None:
            p.kill()
        shutil.rmtree(d, ignore_errors=True)
    notes.append(f"{sent['plans']} plans, {sent['big']} 16 MiB payloads sent")
    if worst:
        ours = Figures(
            float(np.median([w["p50"] for w in worst])),
            float(max(w["p99"] for w in worst)),
            float(max(w["max"] for w in worst)),
            late,
            len(worst),
        )
    else:
        ours = Figures(float("nan"), float("nan"), float("nan"), late, 0)
    return ours, Figures(**bare), "; ".join(notes)


# ---------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="benchmarks.control_loop", description=__doc__)
    ap.add_argument("--bare", nargs=2, type=float, metavar=("RATE_HZ", "DURATION_S"))
    ap.add_argument("--rates", default="250,500")
    ap.add_argument("--conditions", default="quiet,cpu,record,flood")
    ap.add_argument("--duration-s", type=float, default=9.0)
    ap.add_argument("--flood-moves", type=int, default=3)
    ap.add_argument("--saroa-run", default="500", help="rates of the saroa run rows ('' none)")
    args = ap.parse_args(argv)
    if args.bare is not None:
        if _rt_prefix():
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(RT_PRIORITY))
        f = bare_timer(args.bare[0], args.bare[1])
        print(json.dumps(f.__dict__))
        return 0
    from planning.timing import preload

    preload()
    print(f"load average {os.getloadavg()[0]:.1f}; uid {os.geteuid()}; bare timer "
          f"{'SCHED_FIFO ' + str(RT_PRIORITY) if _rt_prefix() else 'SCHED_OTHER'}")  # fmt: skip
    head = (
        f"{'loop':12s} {'Hz':>4s} {'condition':9s} | {'p50 ms':>7s} {'p99 ms':>7s} "
        f"{'max ms':>8s} {'late':>5s} | bare: {'p50':>7s} {'p99':>7s} {'max':>8s} {'late':>5s}"
        f" | p99 ratio"
    )
    print(head)
    print("-" * len(head))
    rows: list[tuple[str, float, str, Figures, Figures, str]] = []
    for rate in [float(r) for r in args.rates.split(",") if r]:
        for cond in [c for c in args.conditions.split(",") if c]:
            if cond == "flood":
                ours, bare, note = flood(rate, args.flood_moves)
                name = "saroa serve"
            else:
                ours, bare, note = control_loop(rate, cond, args.duration_s)
                name = "control"
            rows.append((name, rate, cond, ours, bare, note))
            _print_row(rows[-1])
    for rate in [float(r) for r in args.saroa_run.split(",") if r]:
        for cond in ("quiet", "cpu"):
            ours, bare, note = saroa_run(rate, cond)
            rows.append(("saroa run", rate, cond, ours, bare, note))
            _print_row(rows[-1])
    return 0


def _print_row(row: tuple[str, float, str, Figures, Figures, str]) -> None:
    name, rate, cond, ours, bare, note = row
    ratio = ours.p99 / bare.p99 if bare.p99 > 0 else float("nan")
    print(
        f"{name:12s} {rate:4.0f} {cond:9s} | {ours.cells()} | bare: {bare.cells()} | "
        f"{ratio:5.2f}  {note}",
        flush=True,
    )


if __name__ == "__main__":
    raise SystemExit(main())
