"""The command path under abuse (issue 9): estop reaction from a malformed body, and plans and
a move under a 16 MiB payload flood, each beside its quiet peer measured in the same run.

1. **Estop reaction.** During a move, ``estop`` with a body that is not JSON (``STOP``, one
   0xff byte, 70 kB of spaces inside ``{}``) and, as the peer, the well-formed ``{}``. The
   reaction time is from just before the zenoh query to the first CiA 402 quick-stop
   controlword (0x6040 ``0xxx x01x``) on the bus, as the simulated drives saw it (their own
   frame record, on the same CLOCK_MONOTONIC), and to the estop's reply. Target: the next
   control cycle (4 ms at 250 Hz) plus the bus.
2. **16 MiB flood.** A second client sends 16 MiB payloads to ``plan`` as fast as zenoh
   takes them (the transport drops them before they are copied into Python: its
   ``max_message_size``) while a first one times ``plan`` round trips, then a move runs
   under the flood; the peer rows are the same without the flood.
3. **Consecutive moves under both floods** (issue 10's acceptance): ``--moves`` moves in a
   row between two tips at 250 Hz with recording on, while one client floods ``plan`` with
   real plans (a new goal each, so each is planned) and another with 16 MiB payloads; the
   peer is the same number of moves with no flood. Each move's outcome is counted, timing
   stops (feedback age, late cycles, deadline, heartbeat, the drives' SYNC loss) apart, with
   the worst cycle lateness the control process measured.

    .venv/bin/python -m benchmarks.command_path [--runs 12] [--moves 50]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import socket
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from drivers import cia402
from service import api
from service.client import SaroaClient, ServiceError
from service.server import SaroaService
from service.settings import load_settings

FAR = (700.0, 87.0, -400.0)
HOME = (810.0, 0.0, -360.0)
NEAR = (795.0, 20.0, -365.0)
BODIES: dict[str, bytes] = {
    "{} (peer)": b"{}",
    "STOP": b"STOP",
    "0xff": b"\xff",
    "70 kB spaces": b"{" + b" " * 70_000 + b"}",
}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _quick_stop_after(frames: list[tuple[float, int, bytes]], t0: float, nodes: range) -> float:
    """Seconds from ``t0`` to the first RPDO1 with a quick-stop controlword after it."""
    cobs = {cia402.rpdo1_cob_id(n) for n in nodes}
    for t, cob, data in frames:
        if t < t0 or cob not in cobs or len(data) < 6:
            continue
        cw = int.from_bytes(data[4:6], "little")
        if cia402.decode_controlword(cw) is cia402.Command.QUICK_STOP:
            return t - t0
    return float("nan")


def _pct(v: list[float]) -> str:
    a = np.asarray([x for x in v if np.isfinite(x)]) * 1e3
    if not a.size:
        return "n/a"
    return (
        f"p50 {np.percentile(a, 50):6.2f}  p99 {np.percentile(a, 99):6.2f}  max {a.max():6.2f} ms"
    )


def _moving(c: SaroaClient, goal: tuple[float, float, float]) -> None:
    resp = c.execute(api.ExecuteRequest(plan=api.PlanRequest(goal=api.TipTarget(tip_mm=goal))))
    if not resp.accepted:
        raise RuntimeError(f"move refused: {resp.reason}")
    t_end = time.monotonic() + 10.0
    while c.state().operating_state != "BUSY" and time.monotonic() < t_end:
        time.sleep(0.01)
    time.sleep(0.6)


def _recover(c: SaroaClient) -> None:
    t_end = time.monotonic() + 20.0
    while c.state().operating_state == "BUSY" and time.monotonic() < t_end:
        time.sleep(0.05)
    r = c.command("reset")
    if not r.ok:
        c.recover_and_wait()


def estop_rows(svc: SaroaService, c: SaroaClient, runs: int) -> None:
    assert svc.control is not None and svc.control.sim is not None
    sim = svc.control.sim
    nodes = range(1, 6)
    print("\n1. estop during a move: request -> quick-stop controlword on the bus / -> reply")
    for label, body in BODIES.items():
        bus: list[float] = []
        reply: list[float] = []
        for k in range(runs):
            _moving(c, FAR if k % 2 == 0 else HOME)
            sim.clear_frames()
            t0 = time.monotonic()
            raw = c.call_raw("estop", body)
            reply.append(time.monotonic() - t0)
            ok = api.CommandResponse.model_validate_json(raw).ok
            time.sleep(0.2)
            bus.append(_quick_stop_after(sim.frames(), t0, nodes) if ok else float("nan"))
            _recover(c)
        print(f"   {label:14s} bus  {_pct(bus)}   reply {_pct(reply)}   ({runs} runs)")


def flood_rows(endpoint: str, c: SaroaClient, seconds: float) -> None:
    print("\n2. plan round trips, then a move, without and with a 16 MiB payload flood")
    for flood in (False, True):
        stop = threading.Event()
        sent = [0]

        th = threading.Thread(target=_flooder, args=(endpoint, stop, sent), daemon=True)
        if flood:
            th.start()
            time.sleep(1.0)
        lat: list[float] = []
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            t0 = time.monotonic()
            try:
                c.plan(api.PlanRequest(goal=api.TipTarget(tip_mm=NEAR)))
                lat.append(time.monotonic() - t0)
            except ServiceError as exc:
                print(f"      plan failed: {exc}")
        resp, final = c.execute_and_wait(
            api.ExecuteRequest(plan=api.PlanRequest(goal=api.TipTarget(tip_mm=FAR)))
        )
        moved = final.result if final is not None else f"rejected: {resp.reason}"
        late = (final.metrics or {}).get("late_cycles") if final is not None else None
        rss = _rss_mb(os.getpid())
        stop.set()
        if flood:
            th.join(5.0)
        label = f"flood ({sent[0]} x 16 MiB)" if flood else "quiet (peer)"
        print(
            f"   {label:26s} plan {_pct(lat)}  move: {moved}, late cycles {late}, "
            f"service RSS {rss:.0f} MB"
        )
        c.execute_and_wait(
            api.ExecuteRequest(plan=api.PlanRequest(goal=api.TipTarget(tip_mm=HOME)))
        )


def _flooder(endpoint: str, stop: threading.Event, sent: list[int]) -> None:
    """16 MiB payloads to ``plan`` until ``stop`` (the flood only has to keep coming)."""
    with SaroaClient(endpoint, timeout_s=2.0) as f:
        blob = b"x" * (16 * 1024 * 1024)
        while not stop.is_set():
            with contextlib.suppress(Exception):
                f.session.get(f"{f.prefix}/plan", payload=blob, timeout=0.5)
            sent[0] += 1


TIMING_STOP = re.compile(
    r"feedback age|feedback [\d.]+ ms old|feedback stale|late|deadline|heartbeat|0x8100|0x8130"
)


def moves_rows(endpoint: str, c: SaroaClient, moves: int, rows: tuple[bool, ...]) -> None:
    print(f"\n3. {moves} consecutive moves, recording on, without and with both floods")
    for flood in rows:
        stop = threading.Event()
        sent, plans = [0], [0]
        threads = [
            threading.Thread(target=_flooder, args=(endpoint, stop, sent), daemon=True),
            threading.Thread(target=_plan_flooder, args=(endpoint, stop, plans), daemon=True),
        ]
        if flood:
            for th in threads:
                th.start()
            time.sleep(1.0)
        outcomes: dict[str, int] = {}
        timing: list[str] = []
        late_max_ms: list[float] = []
        late_cycles = 0
        dumped = False
        for k in range(moves):
            goal = FAR if k % 2 == 0 else HOME
            try:
                resp, final = c.execute_and_wait(
                    api.ExecuteRequest(plan=api.PlanRequest(goal=api.TipTarget(tip_mm=goal)))
                )
            except ServiceError as exc:
                outcomes["client error"] = outcomes.get("client error", 0) + 1
                print(f"      move {k}: {exc}")
                if "timeout" in str(exc) and not dumped:
                    dumped = True
                    _dump_service_threads()
                continue
            result: str = (final.result or "none") if final is not None else "rejected"
            reason = final.reason if final is not None else resp.reason
            if result == "stopped_by_safety" and TIMING_STOP.search(reason):
                result = "timing stop"
                timing.append(reason)
            outcomes[result] = outcomes.get(result, 0) + 1
            metrics = (final.metrics or {}) if final is not None else {}
            jitter = metrics.get("period_jitter_s") or {}
            if jitter.get("max") is not None:
                late_max_ms.append(1e3 * float(jitter["max"]))
            late_cycles += int(metrics.get("late_cycles") or 0)
            if result != "succeeded":
                print(f"      move {k}: {result}: {reason}")
                _recover(c)
        stop.set()
        if flood:
            for th in threads:
                th.join(5.0)
        label = f"flood ({sent[0]} x 16 MiB, {plans[0]} plans)" if flood else "quiet (peer)"
        worst = f"{max(late_max_ms):.2f} ms" if late_max_ms else "n/a"
        counts = ", ".join(f"{v} {k}" for k, v in sorted(outcomes.items()))
        print(
            f"   {label:40s} {counts}; timing stops {len(timing)}; late cycles {late_cycles}; "
            f"worst period error {worst}"
        )


def _dump_service_threads() -> None:
    """Where the in-process service's threads are (the first time a move times out)."""
    import sys
    import traceback

    names = {t.ident: t.name for t in threading.enumerate()}
    for ident, frame in sys._current_frames().items():
        name = names.get(ident, "?")
        if name.startswith(("saroa", "prepare", "lifecycle")) or "prepar" in name:
            stack = "".join(traceback.format_stack(frame)[-6:])
            print(f"      thread {name}:\n{stack}")


def _plan_flooder(endpoint: str, stop: threading.Event, plans: list[int]) -> None:
    """Real plans back to back, each to a new goal near NEAR (so none is a cache hit)."""
    rng = np.random.default_rng(7)
    with SaroaClient(endpoint, timeout_s=30.0) as f:
        while not stop.is_set():
            goal = tuple(float(v) for v in np.asarray(NEAR) + rng.uniform(-8.0, 8.0, 3))
            with contextlib.suppress(Exception):
                f.plan(api.PlanRequest(goal=api.TipTarget(tip_mm=goal)))
            plans[0] += 1


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return float(line.split()[1]) / 1024.0
    return float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=12, help="estops per body")
    ap.add_argument("--flood-s", type=float, default=6.0, help="seconds of plans per row")
    ap.add_argument("--moves", type=int, default=50, help="consecutive moves per row (0: skip)")
    ap.add_argument("--only-moves", action="store_true", help="run section 3 only")
    ap.add_argument("--flood-only", action="store_true", help="section 3: the flood row only")
    args = ap.parse_args()
    d = Path(tempfile.mkdtemp(prefix="saroa-cmdpath-"))
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    s = load_settings(
        listen=endpoint,
        data_dir=d,
        recordings_dir=d / "rec",
        journal_path=d / "j.jsonl",
        record=bool(args.moves),  # section 3 records, as the product does by default
    )
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    svc = SaroaService(s)
    svc.start()
    try:
        assert svc.worker is not None
        svc.worker.wait_ready(120.0)
        with SaroaClient(endpoint, timeout_s=60.0) as c:
            assert c.command("enable").ok
            _recover(c)
            if not args.only_moves:
                estop_rows(svc, c, args.runs)
                flood_rows(endpoint, c, args.flood_s)
            if args.moves:
                moves_rows(endpoint, c, args.moves, (True,) if args.flood_only else (False, True))
    finally:
        svc.stop("benchmark done")
    print(f"\nload average {os.getloadavg()[0]:.1f} at the end")


if __name__ == "__main__":
    main()
