"""Service figures over zenoh on loopback: plan round trips and ``measured_js``.

Run: ``.venv/bin/python -m benchmarks.service``. Starts the service in-process (simulated arm
on the virtual bus, zenoh peer on a free loopback port, multicast off) and a client session.
Prints the plan request round trip (p50, p99) on a cold and on a cached roadmap, the
``measured_js`` publication rate and latency (publish stamp to receipt, same clock), and
pause/resume: the ``pause`` and ``resume`` reply round trips (``resume`` re-times the rest
of the path in the planning process and preflights it) and the time from ``pause`` to the
PAUSED state (the controlled stop along the path).
"""

from __future__ import annotations

import json
import socket
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from planning.timing import preload
from service import api
from service.client import SaroaClient
from service.server import SaroaService
from service.settings import load_settings

GOALS = [(795.0, 20.0, -365.0), (800.0, 30.0, -370.0), (790.0, 10.0, -380.0), (700.0, 87.0, -400.0)]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def pct(xs: list[float]) -> str:
    a = np.asarray(xs) * 1e3
    return f"p50 {np.percentile(a, 50):7.1f} ms  p99 {np.percentile(a, 99):7.1f} ms  (n={len(a)})"


def main() -> None:
    preload()
    d = Path(tempfile.mkdtemp())
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = load_settings(
        listen=endpoint, recordings_dir=d / "rec", journal_path=d / "j.jsonl", record=False
    )
    svc = SaroaService(settings)
    svc.start()
    try:
        assert svc.worker is not None
        svc.worker.wait_ready()
        with SaroaClient(endpoint, timeout_s=60.0) as c:
            cold: list[float] = []
            for scene, seed in (
                ("bladder", 0),
                ("cholecystectomy", 0),
                ("bladder", 1),
                ("cholecystectomy", 1),
                ("bladder", 2),
            ):
                goal = (700.0, 87.0, -400.0) if scene == "bladder" else (560.0, -40.0, -400.0)
                start = (810.0, 0.0, -360.0) if scene == "bladder" else (700.0, 20.0, -330.0)
                req = api.PlanRequest(
                    scene=scene,
                    seed=seed,
                    start=api.TipTarget(tip_mm=start),
                    goal=api.TipTarget(tip_mm=goal),
                )
                t0 = time.perf_counter()
                r = c.plan(req)
                cold.append(time.perf_counter() - t0)
                assert r.status == "success", r.reason
            cached: list[float] = []
            for i in range(60):
                req = api.PlanRequest(goal=api.TipTarget(tip_mm=GOALS[i % len(GOALS)]))
                t0 = time.perf_counter()
                r = c.plan(req)
                cached.append(time.perf_counter() - t0)
                assert r.status == "success", r.reason
            state: list[float] = []
            for _ in range(200):
                t0 = time.perf_counter()
                c.state()
                state.append(time.perf_counter() - t0)
            samples: list[tuple[float, float]] = []

            def on_js(sample: object) -> None:
                msg = json.loads(sample.payload.to_bytes())  # type: ignore[attr-defined]
                samples.append((time.monotonic(), float(msg["t_s"])))

            sub = c.session.declare_subscriber(f"{svc.prefix}/measured_js", on_js)
            time.sleep(5.0)
            sub.undeclare()  # type: ignore[no-untyped-call]
            pauses = pause_resume(c)
        print("== plan request round trip over zenoh (loopback, includes TOPPRA timing)")
        print(f"  cold roadmap (first request per scene and seed): {pct(cold)}")
        print(f"  cached roadmap:                                  {pct(cached)}")
        print(f"  state query:                                     {pct(state)}")
        if len(samples) > 2:
            recv = np.array([s[0] for s in samples])
            lat = np.array([s[0] - s[1] for s in samples]) * 1e3
            rate = (len(recv) - 1) / (recv[-1] - recv[0])
            print("== measured_js publication")
            print(
                f"  rate {rate:.1f} Hz (configured {1 / settings.state_period_s:.0f} Hz); "
                f"latency p50 {np.percentile(lat, 50):.2f} ms, p99 {np.percentile(lat, 99):.2f}"
                f" ms, max {lat.max():.2f} ms"
            )
        print("== pause and resume (the bladder default move, paused at 20-60 %)")
        for label, key in (
            ("pause reply", "pause_rtt"),
            ("pause to PAUSED (the stop along the path)", "to_paused"),
            ("resume reply (re-time, preflight, start)", "resume_rtt"),
        ):
            print(f"  {label:44s} {pct(pauses[key])}")
        print(
            f"  resumed moves that succeeded: {pauses['ok'][0]:.0f} of {len(pauses['pause_rtt'])}"
            f" ({pauses['skipped'][0]:.0f} more moves were stopped by a host stall before the"
            " pause; the embedded default shares one interpreter with the simulated drives)"
        )
    finally:
        svc.stop("benchmark done")


def _wait_state(c: SaroaClient, state: str, timeout_s: float) -> float:
    t_end = time.perf_counter() + timeout_s
    while time.perf_counter() < t_end:
        if c.state().operating_state == state:
            return time.perf_counter()
        time.sleep(0.002)
    raise RuntimeError(f"not {state} within {timeout_s} s: {c.state().reason}")


def _collector(updates: list[api.OperationUpdate]) -> Callable[[Any], None]:
    def on_update(sample: Any) -> None:
        updates.append(api.OperationUpdate.model_validate_json(sample.payload.to_bytes()))

    return on_update


def pause_resume(c: SaroaClient, n: int = 5) -> dict[str, list[float]]:
    """Pause each of ``n`` moves part-way, resume it, and time the steps."""
    out: dict[str, list[float]] = {
        "pause_rtt": [],
        "to_paused": [],
        "resume_rtt": [],
        "ok": [0],
        "skipped": [0],
    }
    assert c.command("enable").ok and c.command("reset").ok, c.state().reason
    home, far = GOALS[0], GOALS[3]
    for i in range(n):
        updates: list[api.OperationUpdate] = []
        resp = c.execute(api.ExecuteRequest(plan=api.PlanRequest(goal=api.TipTarget(tip_mm=far))))
        assert resp.accepted, resp.reason
        key = f"{c.prefix}/operation/{resp.operation_id}"
        sub = c.session.declare_subscriber(key, _collector(updates))
        frac = 0.2 + 0.1 * i
        t_end = time.perf_counter() + 30.0
        while not any(u.progress > frac for u in updates) and time.perf_counter() < t_end:
            time.sleep(0.005)
        t0 = time.perf_counter()
        r = c.command("pause")
        if not r.ok:  # a host stall stopped the move first (see _reset)
            sub.undeclare()  # type: ignore[no-untyped-call]
            out["skipped"][0] += 1
            _reset(c)
            c.execute_and_wait(
                api.ExecuteRequest(plan=api.PlanRequest(goal=api.TipTarget(tip_mm=home)))
            )
            _reset(c)
            continue
        out["pause_rtt"].append(time.perf_counter() - t0)
        out["to_paused"].append(_wait_state(c, "PAUSED", 10.0) - t0)
        t1 = time.perf_counter()
        r = c.command("resume")
        out["resume_rtt"].append(time.perf_counter() - t1)
        assert r.ok, r.reason
        t_end = time.perf_counter() + 30.0
        while not any(u.phase == "final" for u in updates) and time.perf_counter() < t_end:
            time.sleep(0.01)
        sub.undeclare()  # type: ignore[no-untyped-call]
        final = [u for u in updates if u.phase == "final"]
        out["ok"][0] += bool(final and final[-1].result == "succeeded")
        _reset(c)
        c.execute_and_wait(
            api.ExecuteRequest(plan=api.PlanRequest(goal=api.TipTarget(tip_mm=home)))
        )
        _reset(c)
    return out


def _reset(c: SaroaClient) -> None:
    """After a host stall stopped the arm (the embedded default shares one interpreter with
    the simulated drives): reset, or realign and reset."""
    if c.state().operating_state != "FAULT":
        return
    if not c.command("reset").ok:
        resp, final = c.recover_and_wait()
        assert resp.accepted and final is not None and final.result == "succeeded", resp.reason


if __name__ == "__main__":
    main()
