"""Per-cycle cost of the safety checks: ``python -m safety.bench``.

Not part of the monitor (nothing in ``safety`` imports it). It times, per control cycle,
``check_setpoint`` + ``check_measured`` (+ ``SafetyMonitor.step`` + ``gate_setpoint``) on

* the setpoints of the joint planner's timed trajectory in each paper scene (far from
  organs: closed-form bounds clear the ellipsoids), and
* configurations whose shaft or tip is 2.5-6 mm from an organ (inside the warning band:
  the exact ellipsoid distances are solved every cycle; the worst case for the scalar path).

and prints p50 / p99 / max in microseconds. The measured and drive inputs are small
stand-ins with the fields of ``drivers.base.MeasuredState`` / ``DriveStatus`` (attribute
access costs the same). Wall-clock figures belong here, never in the tests.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

import numpy as np
from numpy.typing import NDArray

from safety.checks import check_measured, check_setpoint
from safety.config import SafetyLimits
from safety.monitor import MonitorInputs, SafetyMonitor

FloatArray = NDArray[np.float64]


class _Status(Enum):
    OK = "ok"


class _State(Enum):
    OPERATION_ENABLED = "OPERATION ENABLED"


@dataclass(frozen=True)
class _Node:
    node_id: int
    heartbeat_age_s: float = 0.02
    heartbeat_lost: bool = False
    feedback_age_s: float = 0.002
    feedback_stale: bool = False
    following_error: bool = False
    fault: bool = False
    emcy_active: bool = False
    cia402_state: _State = _State.OPERATION_ENABLED


@dataclass(frozen=True)
class _Drive:
    nodes: tuple[_Node, ...] = tuple(_Node(i + 1) for i in range(5))
    emcy: tuple[Any, ...] = ()
    rx_errors: int = 0
    tx_errors: int = 0
    watchdog_tripped: bool = False
    receive_thread_alive: bool = True
    fault: bool = False
    reason: str = "ok"
    last_error: str = ""


@dataclass(frozen=True)
class _Measured:
    q_rad: FloatArray
    qd_rad_s: FloatArray = field(default_factory=lambda: np.zeros(5))
    age_s: FloatArray = field(default_factory=lambda: np.full(5, 0.002))
    qd_known: bool = True
    status: _Status = _Status.OK
    reason: str = "ok"


def _percentiles(samples_ns: list[int]) -> dict[str, float]:
    a = np.asarray(samples_ns, dtype=np.float64) / 1e3
    return {
        "n": float(a.size),
        "p50_us": float(np.percentile(a, 50)),
        "p99_us": float(np.percentile(a, 99)),
        "max_us": float(a.max()),
    }


def measure_cycles(
    q_rad: FloatArray,
    kin: Any,
    scene: Any,
    limits: SafetyLimits,
    *,
    with_monitor: bool = True,
    repeat: int = 1,
    hold: bool = False,
) -> dict[str, float]:
    """Time one cycle's checks for each row of ``q_rad`` (N, 5) as the setpoint (and, one
    period later, the measurement; with ``hold`` the row is also the previous setpoint and
    the measurement: unrelated rows would trip the step-velocity check every cycle).
    Returns ``n``, ``p50_us``, ``p99_us``, ``max_us``."""
    dt = limits.control_period_s
    drive = _Drive()
    monitor = SafetyMonitor(limits, t_s=0.0)
    samples: list[int] = []
    prev = q_rad[0]
    t = 0.0
    check_setpoint(prev, prev, dt, kin, scene, limits, t)  # build the cached model
    for _ in range(repeat):
        for q in q_rad:
            t += dt
            if hold:
                prev = q
            meas = _Measured(prev)
            t0 = time.perf_counter_ns()
            s_ev = check_setpoint(q, prev, dt, kin, scene, limits, t)
            m_ev = check_measured(meas, prev, drive, kin, scene, limits, t, 0.0, prev_drive=drive)
            if with_monitor:
                monitor.step(MonitorInputs(s_ev, q, m_ev, at_rest=False), t)
                monitor.gate_setpoint(q)
            samples.append(time.perf_counter_ns() - t0)
            prev = q
    return _percentiles(samples)


def near_organ_configurations(
    kin: Any, scene: Any, organ: str, n: int, *, lo_mm: float = 2.5, hi_mm: float = 6.0
) -> FloatArray:
    """``n`` reachable configurations whose clearance to ``organ`` is in ``[lo, hi]`` mm."""
    prim = next(p for p in scene.primitives if p.name == organ)
    port = np.asarray(scene.port_mm)
    rng = np.random.default_rng(0)
    out: list[FloatArray] = []
    tries = 0
    while len(out) < n and tries < 50 * n:
        tries += 1
        target = prim.center_mm + 0.6 * prim.radii_mm * rng.uniform(-1, 1, 3)
        direction = (target - port) / np.linalg.norm(target - port)
        want = rng.uniform(lo_mm, hi_mm)
        a, b = 10.0, float(np.linalg.norm(target - port))
        for _ in range(40):
            mid = 0.5 * (a + b)
            c = float(scene.clearance_mm((port + mid * direction)[None])[organ][0])
            a, b = (mid, b) if c > want else (a, mid)
        res = kin.ik((port + a * direction)[None])
        if res.ok[0]:
            out.append(np.asarray(res.q5d_rad[0]))
    return np.asarray(out)


def main() -> None:
    from planning.kinematics import SaroaKinematics
    from planning.planner import make_planner
    from planning.robot import load_robot
    from planning.scene import load_builtin_scene

    limits = SafetyLimits()
    organs = {"bladder": "bladder", "cholecystectomy": "liver"}
    print("per cycle, us: checks = check_setpoint + check_measured; cycle = checks +")
    print("monitor.step + gate_setpoint (gc on)")
    print(f"{'case':40s} {'n':>6s} {'checks p50':>10s} {'p99':>7s} {'cycle p50':>10s} {'p99':>7s}")
    for name, organ in organs.items():
        scene = load_builtin_scene(name)
        kin = SaroaKinematics(load_robot(), scene.setup)
        plan = make_planner("joint", kin, scene).plan(
            np.asarray(scene.spec.default_start_mm), np.asarray(scene.spec.default_goal_mm)
        )
        q_traj = plan.q_rad
        try:
            from planning.timing import time_parameterize

            traj = time_parameterize(plan.q_rad, kin.robot, kin)
            if traj.ok:
                q_traj = traj.q_rad
        except Exception as exc:  # a bench: use the untimed path if timing is unavailable
            print(f"  (timing unavailable: {exc}; using the planner's samples)")
        near = near_organ_configurations(kin, scene, organ, 400)
        for label, qs, rep, hold in (
            (f"{name}: timed trajectory", q_traj, 2, False),
            (f"{name}: 2.5-6 mm from the {organ}", near, 5, True),
        ):
            c = measure_cycles(qs, kin, scene, limits, repeat=rep, with_monitor=False, hold=hold)
            f = measure_cycles(qs, kin, scene, limits, repeat=rep, with_monitor=True, hold=hold)
            print(
                f"{label:40s} {int(c['n']):6d} {c['p50_us']:10.1f} {c['p99_us']:7.1f} "
                f"{f['p50_us']:10.1f} {f['p99_us']:7.1f}"
            )


if __name__ == "__main__":
    main()
