"""Service figures over zenoh on loopback: plan round trips and ``measured_js``.

Run: ``.venv/bin/python -m benchmarks.service``. Starts the service in-process (simulated arm
on the virtual bus, zenoh peer on a free loopback port, multicast off) and a client session.
Prints the plan request round trip (p50, p99) on a cold and on a cached roadmap, and the
``measured_js`` publication rate and latency (publish stamp to receipt, same clock).
"""

from __future__ import annotations

import json
import socket
import tempfile
import time
from pathlib import Path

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
    finally:
        svc.stop("benchmark done")


if __name__ == "__main__":
    main()
