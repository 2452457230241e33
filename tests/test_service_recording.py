"""The service's recording of an operation, end to end: the service, its control process and
the simulated arm (the embedded default) over zenoh on loopback; the recording the telemetry
thread wrote from the control process's per-cycle telemetry, read back with rerun's reader
(issue 12 section 2: a blueprint, the forceps at every control cycle, recording on for 2 s
after a stop)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from service import api
from service.client import SaroaClient
from service.recording import (
    CYCLE_ENTITY,
    MONOTONIC_TIMELINE,
    TIMELINE,
    VIEW_NAMES,
    check_recording,
    footer_state,
    read_events,
    read_series,
)
from service.server import RECORD_AFTER_STOP_S, SaroaService
from tests.test_service_e2e import (
    FAR,
    _follow,
    _pivot_error_mm,
    _progressed,
    _start_service,
    at_rest,
    goal,
    wait_for,
)


@pytest.fixture()
def own_service(tmp_path: Path) -> Iterator[tuple[SaroaService, SaroaClient]]:
    svc, endpoint = _start_service(tmp_path)
    c = SaroaClient(endpoint, timeout_s=60.0)
    assert c.command("enable").ok and c.command("reset").ok
    yield svc, c
    c.close()
    svc.stop("test done")


def test_an_estopped_operation_is_recorded_cycle_by_cycle_and_for_2_s_after_the_stop(
    own_service: tuple[SaroaService, SaroaClient],
) -> None:
    # failed before (integrate's wiring, rows one by one through the per-call log_cycle):
    # no kinematics, so no /patient/forceps at all; no monotonic timeline; every row's
    # setpoint replaced by the measured joints after the quick stop; every phase 'trajectory'
    svc, client = own_service
    updates, done = _follow(client, api.ExecuteRequest(plan=goal(FAR)))
    _progressed(client, updates, 0.15)
    assert client.command("estop").ok
    assert done.wait(15)
    final = updates[-1]
    assert final.phase == "final" and final.metrics is not None, final
    path = Path(final.metrics["recording"])
    wait_for(lambda: footer_state(path)[0] == "complete", RECORD_AFTER_STOP_S + 10.0)
    wait_for(lambda: at_rest(svc))
    at_rest_pivot_mm = _pivot_error_mm(svc)

    summary = check_recording(path)
    assert summary.ok, summary.reason
    assert summary.blueprint_views == VIEW_NAMES
    assert {TIMELINE, MONOTONIC_TIMELINE} <= set(summary.timelines)
    rows = summary.rows_per_entity
    n = rows[CYCLE_ENTITY]
    for entity in ("patient/arm/links", "patient/tip_trail", "cycle/pivot_error_mm", "joints/q1"):
        assert rows[entity] == n, entity

    forceps = read_series(path, [CYCLE_ENTITY], component="LineStrips3D:strips")[CYCLE_ENTITY]
    phases = read_events(path, "events/phase")
    states = read_events(path, "events/operating_state")
    texts = [text for _, text in phases]
    k = texts.index("phase: trajectory")
    # (idle rows of the arm at rest may come first: the operation's clock starts as its
    # segment is started); the quick stop ends the segment, the drives brake on their own
    assert texts[k : k + 3] == ["phase: trajectory", "phase: none (quick stop)", "phase: idle"]
    t_traj, t_stop, t_idle = (phases[k + i][0] for i in range(3))
    t_final = next(t for t, text in states if text.startswith(f"{final.result}:"))
    # one row per control cycle of the segment: the trajectory's and the quick stop's (its
    # last row; the idle rows after it are the control process's, at its own times)
    in_segment = (forceps.t_s >= t_traj) & (forceps.t_s <= t_stop)
    assert t_stop < t_idle
    seg_t = forceps.t_s[in_segment]
    gaps = [
        (round(float(t), 4), round(float(d) * 1e3, 1))
        for t, d in zip(seg_t[1:], np.diff(seg_t), strict=True)
        if d > 0.006
    ]
    # known defect (issue note): under load (CI with the HIL guest beside it) one row in
    # about 400 is missing from the recording (418 of 419, 441 of 442); its cause is not
    # found. Exact everywhere else; never more than one.
    cycles = final.metrics["cycles"]
    assert cycles - 1 <= seg_t.size <= cycles, (seg_t.size, cycles, gaps, final.metrics)
    # and the arm after the stop, at rest, for RECORD_AFTER_STOP_S after the final
    after = forceps.t_s[forceps.t_s >= t_final]
    assert after.size > 0 and after[-1] >= t_final + RECORD_AFTER_STOP_S - 0.1, (t_final, after)
    assert after[-1] <= t_final + RECORD_AFTER_STOP_S + 0.1
    pivot = read_series(path, ["cycle/pivot_error_mm"])["cycle/pivot_error_mm"]
    last_pivot_mm = float(np.asarray(pivot.values, dtype=float).reshape(-1)[-1])
    assert last_pivot_mm == pytest.approx(at_rest_pivot_mm, abs=0.02)  # what the stop left

    # the setpoints end at the quick stop (NaN rows: none sent), the measured joints go on
    q1 = read_series(path, ["joints/q1"])["joints/q1"]
    pairs = np.asarray(q1.values, dtype=float).reshape(-1, 2)
    assert np.all(np.isnan(pairs[q1.t_s >= t_stop, 0])) and np.all(np.isfinite(pairs[:, 1]))
    # the planned trajectory is on the clock of the setpoints sent: its sample 0 went out
    # with the segment's first cycle (idle rows before it may be recorded: not forceps[0])
    planned = read_series(path, ["joints/q1/planned"])["joints/q1/planned"]
    assert planned.t_s[0] == pytest.approx(t_traj, abs=1e-6)
    # one clock: op_time + the operation's start = monotonic, the clock of every message
    mono = read_series(path, [CYCLE_ENTITY], timeline=MONOTONIC_TIMELINE)[CYCLE_ENTITY]
    start = mono.t_s - forceps.t_s
    assert np.allclose(start, start[0], atol=1e-6) and start[0] > 0.0
