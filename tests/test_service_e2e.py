"""End to end over zenoh on loopback (multicast scouting off): the service, its control
process and the simulated arm in a process of its own (the embedded default), driven by the
Python client exactly as a remote client would."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from planning.timing import preload
from service import api
from service.client import SaroaClient, ServiceError
from service.control.interface import MonitorSpec
from service.journal import read_journal
from service.server import RECORD_AFTER_STOP_S, SaroaService
from service.settings import load_settings

preload()

HOME = (810.0, 0.0, -360.0)
NEAR = [(795.0, 20.0, -365.0), (800.0, 30.0, -370.0), (790.0, 10.0, -380.0)]
FAR = (700.0, 87.0, -400.0)  # the bladder default goal: a 10 s move around the bladder


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _start_service(d: Path) -> tuple[SaroaService, str]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    s = load_settings(
        listen=endpoint, data_dir=d, recordings_dir=d / "rec", journal_path=d / "j.jsonl"
    )
    svc = SaroaService(s)
    svc.start()
    assert svc.worker is not None
    svc.worker.wait_ready()
    return svc, endpoint


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[SaroaService, str]]:
    svc, endpoint = _start_service(tmp_path_factory.mktemp("svc"))
    yield svc, endpoint
    svc.stop("tests done")


@pytest.fixture()
def own_service(tmp_path: Path) -> Iterator[tuple[SaroaService, SaroaClient]]:
    """A service of its own, for tests that leave the arm latched."""
    svc, endpoint = _start_service(tmp_path)
    c = SaroaClient(endpoint, timeout_s=60.0)
    assert c.command("enable").ok and c.command("reset").ok
    yield svc, c
    c.close()
    svc.stop("test done")


def reset_or_recover(c: SaroaClient) -> None:
    """After a stop: ``reset``; a small pivot error left by a quick stop (each joint brakes
    on its own ramp, 0x6085) is absorbed by the start of the next move, so only a larger one
    makes reset refuse, naming ``recover``, which realigns the arm and resets. Either way the
    arm ends ENABLED (issue 12 section 3: one path from fault to recovery)."""
    r = c.command("reset")
    if not r.ok:
        assert "send recover" in r.reason, r.reason
        assert c.state().operating_state == "FAULT"
        resp, final = c.recover_and_wait()
        assert resp.accepted, resp.reason
        expect(final, "succeeded")
    snap = c.state()
    assert snap.operating_state == "ENABLED", f"{snap.operating_state}: {snap.reason}"


def away_from_far(c: SaroaClient) -> None:
    """The tests' long move goes to FAR: an arm a test left there goes home first (a move
    from FAR to FAR is over at once, and a test that pauses it would find nothing to
    pause)."""
    tip = c.state().tip_mm
    if tip is not None and float(np.linalg.norm(np.subtract(tip, FAR))) < 30.0:
        _resp, final = c.execute_and_wait(api.ExecuteRequest(plan=goal(HOME)))
        expect(final, "succeeded")


def enabled_and_idle(c: SaroaClient) -> None:
    """A module's shared service, ENABLED and idle before the next test: an earlier test
    may have failed mid-move, or left the arm quick-stopped off the pivot."""
    if c.state().operating_state in ("BUSY", "PAUSED"):
        c.command("cancel")
        wait_for(lambda: c.state().operating_state not in ("BUSY", "PAUSED"), 20.0)
    r = c.command("enable")
    assert r.ok, r.reason
    reset_or_recover(c)


@pytest.fixture()
def client(service: tuple[SaroaService, str]) -> Iterator[SaroaClient]:
    _svc, endpoint = service
    c = SaroaClient(endpoint, timeout_s=60.0)
    enabled_and_idle(c)
    away_from_far(c)
    yield c
    c.close()


def goal(tip: tuple[float, float, float]) -> api.PlanRequest:
    return api.PlanRequest(goal=api.TipTarget(tip_mm=tip))


def wait_for(pred, timeout_s: float = 10.0, why=None) -> None:  # type: ignore[no-untyped-def]
    """Poll ``pred``; on timeout fail with ``why()`` (e.g. the service's state and reason)."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if pred():
            return
        time.sleep(0.02)
    raise AssertionError(f"condition not met in time{': ' + why() if why else ''}")


def expect(final: api.OperationUpdate | None, result: str) -> None:
    """The operation's final update has ``result``; the failure names its reason in full."""
    assert final is not None, "no final update"
    assert final.phase == "final", final.phase
    assert final.result == result, f"{final.result}, not {result}: {final.reason}"


def wait_state(c: SaroaClient, state: str, timeout_s: float = 10.0) -> None:
    """Until the operating state is ``state``; the failure names the state and its reason."""

    def why() -> str:
        snap = c.state()
        return f"{snap.operating_state}: {snap.reason}"

    wait_for(lambda: c.state().operating_state == state, timeout_s, why)


def at_rest(svc: SaroaService) -> bool:
    assert svc.control is not None
    st = svc.control.status()
    return bool(st.qd_known and np.all(np.abs(st.measured_qd_rad_s) < 1e-3))


def sim(svc: SaroaService):  # type: ignore[no-untyped-def]
    """The simulated arm's fault-injection handle (its own process)."""
    assert svc.control is not None and svc.control.sim is not None
    return svc.control.sim


def test_service_comes_up_disabled_and_latched_and_is_alive(
    service: tuple[SaroaService, str],
) -> None:
    _svc, endpoint = service
    with SaroaClient(endpoint) as c:
        assert c.alive()
        snap = c.state()
        assert snap.operating_state in ("DISABLED", "ENABLED", "FAULT")
        assert all(v is not None for v in snap.measured_joints_rad)


def test_plan_then_execute_by_id_succeeds(client: SaroaClient, service) -> None:  # type: ignore[no-untyped-def]
    svc, _ = service
    p = client.plan(goal(NEAR[0]))
    assert p.status == "success" and p.plan_id and p.duration_s and p.duration_s > 0
    assert p.metrics is not None and "psi_ave_deg" in p.metrics
    resp, final = client.execute_and_wait(api.ExecuteRequest(plan_id=p.plan_id))
    assert resp.accepted and final is not None
    expect(final, "succeeded")
    assert final.metrics is not None and final.metrics["max_pivot_error_mm"] < 2.0
    assert final.metrics["trajectory_setpoints_after_trip"] == 0
    rec = Path(final.metrics["recording"])
    assert rec.exists() and rec.suffix == ".rrd"
    assert client.state().operating_state == "ENABLED"
    assert at_rest(svc)


def test_concurrent_plan_requests_all_answered(service) -> None:  # type: ignore[no-untyped-def]
    _, endpoint = service
    out: list[api.PlanResponse | Exception] = []

    def one(tip: tuple[float, float, float]) -> None:
        with SaroaClient(endpoint, timeout_s=60.0) as c:
            try:
                out.append(c.plan(goal(tip)))
            except Exception as exc:
                out.append(exc)

    threads = [threading.Thread(target=one, args=(t,)) for t in [*NEAR, FAR]]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert len(out) == 4
    summary = [r if isinstance(r, Exception) else (r.status, r.reason) for r in out]
    assert all(isinstance(r, api.PlanResponse) and r.status == "success" for r in out), summary
    assert len({r.plan_id for r in out if isinstance(r, api.PlanResponse)}) == 4


def test_execute_while_busy_is_rejected_and_preempt_stops_the_first(client, service) -> None:  # type: ignore[no-untyped-def]
    svc, _ = service
    first = client.execute(api.ExecuteRequest(plan=goal(FAR)))
    assert first.accepted
    with pytest.raises(ServiceError) as busy:
        client.execute(api.ExecuteRequest(plan=goal(NEAR[1])))
    assert busy.value.error == "busy"
    time.sleep(1.0)
    resp, final = client.execute_and_wait(api.ExecuteRequest(plan=goal(NEAR[2]), preempt=True))
    assert resp.accepted and final is not None
    # the preempted operation ended with a controlled stop, and none of its setpoints after
    lines = read_journal(svc.settings.journal_path).records
    res = [
        r
        for r in lines
        if r.get("type") == "operation_result" and r.get("operation_id") == first.operation_id
    ]
    assert res and res[-1]["result"] == "cancelled"
    assert res[-1]["summary"]["trajectory_setpoints_after_trip"] == 0
    assert res[-1]["summary"]["stop_ramp_setpoints"] > 0


def test_cancel_mid_motion_is_a_controlled_stop(client, service) -> None:  # type: ignore[no-untyped-def]
    svc, _ = service
    updates: list[api.OperationUpdate] = []
    done = threading.Event()

    def run() -> None:
        _, _final = client.execute_and_wait(
            api.ExecuteRequest(plan=goal(FAR)), on_progress=updates.append
        )
        done.set()

    t = threading.Thread(target=run)
    t.start()
    wait_for(lambda: any(u.phase == "progress" and u.progress > 0.05 for u in updates))
    r = client.command("cancel")
    assert r.ok
    assert done.wait(30)
    final = updates[-1]
    expect(final, "cancelled")
    assert final.metrics is not None and final.metrics["stop_ramp_setpoints"] > 0
    assert final.metrics["trajectory_setpoints_after_trip"] == 0
    wait_for(lambda: at_rest(svc))
    assert client.state().operating_state == "ENABLED"  # a cancel is not a fault


def _follow(
    client: SaroaClient, req: api.ExecuteRequest, accepted: list[api.ExecuteResponse] | None = None
) -> tuple[list[api.OperationUpdate], threading.Event]:
    """Execute and wait in a thread: the updates as they come, and set when it ended."""
    updates: list[api.OperationUpdate] = []
    done = threading.Event()

    def run() -> None:
        resp, _final = client.execute_and_wait(req, on_progress=updates.append)
        if accepted is not None:
            accepted.append(resp)
        done.set()

    threading.Thread(target=run, daemon=True).start()
    return updates, done


def _progressed(client: SaroaClient, updates: list[api.OperationUpdate], fraction: float) -> None:
    """Until the operation's progress passes ``fraction``; the failure names its last update
    (a final one carries the reason it ended) and the service's state."""

    def why() -> str:
        snap = client.state()
        last = updates[-1] if updates else None
        return f"last update {last!r}; state {snap.operating_state}: {snap.reason}"

    wait_for(
        lambda: any(u.phase == "progress" and u.progress > fraction for u in updates), 15.0, why
    )


def test_pause_holds_on_the_path_and_resume_finishes_the_same_move(client, service) -> None:  # type: ignore[no-untyped-def]
    """CRTK pause/resume: a controlled stop along the path that leaves the operation open;
    the arm holds on the path (pivot held), PAUSED; resume streams the rest of the same path
    from rest, and the operation ends succeeded at the plan's goal, in two segments."""
    svc, _ = service
    assert not client.command("pause").ok and not client.command("resume").ok  # nothing runs
    accepted: list[api.ExecuteResponse] = []
    updates, done = _follow(client, api.ExecuteRequest(plan=goal(FAR)), accepted)
    _progressed(client, updates, 0.25)
    r = client.command("pause")
    assert r.ok, r.reason
    wait_state(client, "PAUSED", 10.0)
    wait_for(lambda: any(u.phase == "paused" for u in updates))  # published after the state
    paused = next(u for u in updates if u.phase == "paused")
    op_id = paused.operation_id
    snap = client.state()
    assert snap.operation_id == op_id and not snap.fault_latched
    wait_for(lambda: at_rest(svc))
    assert _pivot_error_mm(svc) < 1.0  # stopped along the path: the pivot is held
    assert not client.command("pause").ok  # already paused
    with pytest.raises(ServiceError) as busy:  # one operation at a time, paused or not
        client.execute(api.ExecuteRequest(plan=goal(NEAR[0])))
    assert busy.value.error == "busy" and "paused" in busy.value.message
    time.sleep(0.3)
    assert not done.is_set() and client.state().operating_state == "PAUSED"
    r = client.command("resume")
    assert r.ok, r.reason
    assert done.wait(40)
    final = updates[-1]
    expect(final, "succeeded")
    assert final.operation_id == op_id and final.metrics is not None
    assert final.metrics["segments"] == 2 and final.metrics["max_pivot_error_mm"] < 1.0
    assert final.progress == pytest.approx(1.0)
    prog = [u.progress for u in updates]
    assert prog == sorted(prog), prog  # progress never goes back across the pause
    assert [u.phase for u in updates].count("resumed") == 1
    # the recording holds the plan's trajectory and the resumed segment's, for replay
    from service.recording import check_recording

    # the recording goes on for RECORD_AFTER_STOP_S after the final (the arm after the stop)
    t_end = time.monotonic() + RECORD_AFTER_STOP_S + 5.0
    summary = check_recording(final.metrics["recording"])
    while not summary.ok and time.monotonic() < t_end:
        time.sleep(0.5)
        summary = check_recording(final.metrics["recording"])
    assert summary.ok, summary.reason
    assert {"trajectory/q_rad", "trajectory/segment_2/q_rad"} <= set(summary.entity_paths), (
        summary.entity_paths
    )
    # at the plan's goal, by the simulated arm's own account
    assert accepted and accepted[0].plan is not None
    goal_q = accepted[0].plan.path[-1].joints_rad
    np.testing.assert_allclose(sim(svc).true_q_rad(), goal_q, atol=0.01)
    records = read_journal(svc.settings.journal_path).records
    mine = [r for r in records if r.get("operation_id") == op_id]
    kinds = [r["type"] for r in mine]
    assert kinds.index("operation_paused") < kinds.index("operation_resumed")
    assert mine[-1]["type"] == "operation_result" and mine[-1]["result"] == "succeeded"
    # the final figures count both segments: the pause ramp, and the samples before it
    resumed = next(r for r in mine if r["type"] == "operation_resumed")
    resumed_samples = round(resumed["duration_s"] * svc.settings.rate_hz) + 1
    assert final.metrics["stop_ramp_setpoints"] > 0, final.metrics
    assert final.metrics["trajectory_setpoints_sent"] > resumed_samples, final.metrics
    assert client.state().operating_state == "ENABLED"


def test_cancel_while_paused_ends_the_operation_cancelled(client) -> None:  # type: ignore[no-untyped-def]
    updates, done = _follow(client, api.ExecuteRequest(plan=goal(FAR)))
    _progressed(client, updates, 0.1)
    assert client.command("pause").ok
    wait_state(client, "PAUSED", 10.0)
    r = client.command("cancel")
    assert r.ok and "cancelled" in r.reason, r.reason
    assert done.wait(10)
    expect(updates[-1], "cancelled")
    assert updates[-1].reason == "cancelled by request while paused"
    assert updates[-1].metrics is not None and updates[-1].metrics["segments"] == 1
    m = updates[-1].metrics  # the paused segment's figures, once (not twice)
    assert m["stop_ramp_setpoints"] > 0 and m["outcome"] == "cancelled", m
    assert m["trajectory_setpoints_sent"] + m["stop_ramp_setpoints"] <= m["cycles"], m
    assert client.state().operating_state == "ENABLED"
    assert not client.command("resume").ok  # nothing is paused any more


def test_a_preempting_execute_ends_the_paused_operation_then_runs(client) -> None:  # type: ignore[no-untyped-def]
    updates, done = _follow(client, api.ExecuteRequest(plan=goal(FAR)))
    _progressed(client, updates, 0.1)
    assert client.command("pause").ok
    wait_state(client, "PAUSED", 10.0)
    resp, final = client.execute_and_wait(api.ExecuteRequest(plan=goal(NEAR[0]), preempt=True))
    assert resp.accepted, resp.reason
    expect(final, "succeeded")
    assert done.wait(10)
    expect(updates[-1], "cancelled")
    assert updates[-1].reason == "preempted by a new request while paused"
    assert client.state().operating_state == "ENABLED"


def test_a_fault_while_paused_stops_the_operation_by_safety(own_service) -> None:  # type: ignore[no-untyped-def]
    svc, client = own_service
    updates, done = _follow(client, api.ExecuteRequest(plan=goal(FAR)))
    _progressed(client, updates, 0.1)
    assert client.command("pause").ok
    wait_state(client, "PAUSED", 10.0)
    sim(svc).inject_emcy(2, 0x2310)
    assert done.wait(10)
    final = updates[-1]
    expect(final, "stopped_by_safety")
    assert final.reason.startswith("while paused: "), final.reason
    assert client.state().operating_state == "FAULT"
    assert not client.command("resume").ok


def test_estop_quick_stops_and_latches_until_reset(own_service) -> None:  # type: ignore[no-untyped-def]
    svc, client = own_service
    resp = client.execute(api.ExecuteRequest(plan=goal(FAR)))
    assert resp.accepted
    time.sleep(1.0)
    assert client.command("estop").ok
    wait_state(client, "FAULT")
    wait_for(lambda: at_rest(svc))
    with pytest.raises(ServiceError) as faulted:
        client.execute(api.ExecuteRequest(plan=goal(NEAR[0])))
    assert faulted.value.error == "faulted"
    reset_or_recover(client)


def test_a_reset_right_after_a_quick_stop_waits_for_rest_and_the_next_move_runs(
    own_service,
) -> None:  # type: ignore[no-untyped-def]
    """A reset sent the moment a quick stop mid-motion has ended the operation, then the next
    move. The quick stop left the wrist a little off the pivot constraint: the state said
    "send reset"; the reset waits for rest and passes; the next move starts with a smooth
    convergence onto the constraint instead of being refused ("send recover first" before)."""
    svc, client = own_service
    updates, done = _follow(client, api.ExecuteRequest(plan=goal(FAR)))
    _progressed(client, updates, 0.2)
    assert client.command("estop").ok
    snap = client.state()
    assert snap.operating_state == "FAULT" and "send reset" in snap.reason, snap.reason
    wait_for(lambda: any(u.phase == "final" for u in updates), 5.0)
    r = client.command("reset")  # the moment the operation has ended
    off = _pivot_error_mm(svc)  # at rest: the reset waited for it
    if not r.ok:  # only above the 1 mm a move absorbs: the reset names recover
        assert off > 0.9 and "send recover" in r.reason, (off, r.reason)
        resp, rfinal = client.recover_and_wait()
        assert resp.accepted, resp.reason
        expect(rfinal, "succeeded")
        off = _pivot_error_mm(svc)  # realigned
    assert client.state().operating_state == "ENABLED"
    resp, final = client.execute_and_wait(api.ExecuteRequest(plan=goal(NEAR[1])))
    assert resp.accepted, resp.reason
    expect(final, "succeeded")
    assert final is not None and final.metrics is not None
    assert final.metrics["max_pivot_error_mm"] <= max(off, 0.05) + 0.3, (off, final.metrics)
    print(f"[absorb] pivot error after the quick stop {off:.3f} mm, move: {resp.reason}")
    assert _pivot_error_mm(svc) < 0.2
    assert done.wait(10)


def test_drive_fault_stops_by_safety_and_latches(own_service) -> None:  # type: ignore[no-untyped-def]
    svc, client = own_service
    events: list[bytes] = []
    sub = client.session.declare_subscriber(
        f"{svc.prefix}/safety", lambda s: events.append(s.payload.to_bytes())
    )
    updates: list[api.OperationUpdate] = []
    done = threading.Event()

    def run() -> None:
        client.execute_and_wait(api.ExecuteRequest(plan=goal(FAR)), on_progress=updates.append)
        done.set()

    t = threading.Thread(target=run)
    t.start()
    wait_for(lambda: any(u.progress > 0.05 for u in updates))
    sim(svc).inject_emcy(4, 0x2310)
    assert done.wait(30)
    final = updates[-1]
    assert final.result == "stopped_by_safety"
    assert final.safety_event is not None and final.safety_event.check in ("emcy", "drive_fault")
    wait_for(lambda: bool(events))
    assert json.loads(events[-1])["check"] in ("emcy", "drive_fault")
    sub.undeclare()
    assert client.state().operating_state == "FAULT"
    wait_for(lambda: at_rest(svc))
    with pytest.raises(ServiceError) as faulted:
        client.execute(api.ExecuteRequest(plan=goal(NEAR[0])))
    assert faulted.value.error == "faulted"
    reset_or_recover(client)
    # the next operation reports its own outcome, not the earlier trip
    resp2, final2 = client.execute_and_wait(api.ExecuteRequest(plan=goal(NEAR[0])))
    assert resp2.accepted, resp2.reason
    expect(final2, "succeeded")
    assert final2 is not None and final2.safety_event is None, final2.safety_event


def _pivot_error_mm(svc: SaroaService) -> float:
    assert svc.control is not None
    return float(svc.control.status().pivot_error_mm)


def test_a_stuck_wrist_breaks_the_pivot_and_recover_realigns_then_resets(own_service) -> None:  # type: ignore[no-untyped-def]
    """q5 jams mid-motion: the monitor quick-stops (following or pivot error) and the arm
    rests with the forceps axis off the port. Once the joint is free, ``recover`` realigns
    it under the monitor and resets; the arm then plans and moves again."""
    svc, client = own_service
    updates: list[api.OperationUpdate] = []
    done = threading.Event()

    def run() -> None:
        client.execute_and_wait(api.ExecuteRequest(plan=goal(FAR)), on_progress=updates.append)
        done.set()

    t = threading.Thread(target=run)
    t.start()
    wait_for(lambda: any(u.progress > 0.1 for u in updates), 20.0)
    sim(svc).stick_joint(5)
    assert done.wait(30)
    assert updates[-1].result == "stopped_by_safety", updates[-1]
    assert client.state().operating_state == "FAULT"
    wait_for(lambda: at_rest(svc))
    sim(svc).stick_joint(5, stuck=False)
    off_mm = _pivot_error_mm(svc)
    assert off_mm > 0.5, off_mm  # the jammed wrist left the axis off the port
    print(f"[recover] pivot error at rest after the jam: {off_mm:.2f} mm")
    progress: list[api.OperationUpdate] = []
    resp, final = client.recover_and_wait(on_progress=progress.append)
    assert resp.accepted, resp.reason
    assert "realignment" in resp.reason and resp.operation_id is not None
    print(f"[recover] {resp.reason}")
    expect(final, "succeeded")
    assert final.metrics is not None and final.metrics["kind"] == "realign"
    assert final.metrics["operating_state"] == "ENABLED", final.metrics
    snap = client.state()
    assert snap.operating_state == "ENABLED" and not snap.fault_latched, snap
    assert svc.control is not None and not svc.control.status().monitor_realignment
    assert "realigned" in snap.reason
    assert _pivot_error_mm(svc) < 0.2  # on the pivot again (encoder quantisation and lag)
    # the journal has the realignment and its outcome
    records = read_journal(svc.settings.journal_path).records
    assert any(r["type"] == "realign" for r in records)
    assert any(
        r["type"] == "operation_result"
        and r.get("kind") == "realign"
        and r["result"] == "succeeded"
        for r in records
    )
    # and the arm moves again
    resp2, final2 = client.execute_and_wait(api.ExecuteRequest(plan=goal(NEAR[0])))
    assert resp2.accepted, resp2.reason
    expect(final2, "succeeded")
    # an aligned arm needs no realignment
    again = client.recover()
    assert not again.accepted and "already aligned" in again.reason


def test_a_plan_never_starts_under_a_realignment_monitor(own_service) -> None:  # type: ignore[no-untyped-def]
    """The realignment's monitor widens the pivot limit: the control process refuses a normal
    segment under it (and the service puts the normal monitor back before any plan)."""
    svc, _client = own_service
    assert svc.control is not None
    stored, resp = svc.plan(goal(NEAR[0]))
    assert stored is not None, resp.reason
    res = svc.control.configure_monitor(
        MonitorSpec("bladder", realignment_pivot_error_start_mm=0.5)
    )
    assert res.ok, res.reason
    try:
        spec = svc._segment_spec("test-op", 1, stored.trajectory)
        refused = svc.control.start_segment(spec)
        assert not refused.ok and "realign" in refused.reason, refused.reason
    finally:
        assert svc.control.configure_monitor(MonitorSpec("bladder")).ok


def test_a_plan_from_the_measured_state_waits_then_reports_it_stale(own_service) -> None:  # type: ignore[no-untyped-def]
    """A plan without a start plans from the measured state. With every drive silent no
    valid state comes: after the MoveIt-style wait the reply is ``state_stale``, naming the
    feedback's age; the service lives on and plans again once the drives speak."""
    svc, client = own_service
    for node in range(1, 6):
        sim(svc).silence(node)
    try:
        wait_for(lambda: not svc.control.status().feedback_ok)
        t0 = time.monotonic()
        with pytest.raises(ServiceError) as stale:
            client.plan(goal(NEAR[0]))
        waited_s = time.monotonic() - t0
    finally:
        for node in range(1, 6):
            sim(svc).silence(node, False)
    assert stale.value.error == "state_stale", stale.value
    assert "no valid measured state within 1.0 s" in stale.value.message
    assert "feedback age" in stale.value.message, stale.value.message
    assert waited_s >= 1.0, waited_s
    wait_for(lambda: svc.control.status().feedback_ok)
    reset_or_recover(client)
    assert client.plan(goal(NEAR[0])).status == "success"


def test_recover_is_refused_while_busy_and_while_disabled(own_service) -> None:  # type: ignore[no-untyped-def]
    _svc, client = own_service
    resp = client.execute(api.ExecuteRequest(plan=goal(FAR)))
    assert resp.accepted
    with pytest.raises(ServiceError) as busy:
        client.recover()
    assert busy.value.error == "busy"
    assert client.command("cancel").ok
    wait_state(client, "ENABLED", 20.0)
    assert client.command("disable").ok
    with pytest.raises(ServiceError) as off:
        client.recover()
    assert off.value.error == "faulted" and "enable" in off.value.message


def test_bad_requests_get_structured_errors(client) -> None:  # type: ignore[no-untyped-def]
    cases = [
        ("plan", b"{not json", "malformed_json"),
        ("plan", b"[1, 2]", "malformed_json"),
        ("plan", b'{"goal": {"tip_mm": [NaN, 0, -400]}}', "malformed_json"),
        ("plan", b'{"goal": {"tip_mm": [1, 2]}}', "invalid_request"),
        ("plan", b'{"goal": {"tip_mm": [700, 87, -400]}, "extra": 1}', "invalid_request"),
        ("plan", b'{"scene": "kidney", "goal": {"tip_mm": [700, 87, -400]}}', "unknown_scene"),
        ("plan", b'{"goal": {"tip_mm": [705, -26, -330]}}', "invalid_request"),
        ("plan", b"x" * (api.MAX_PAYLOAD_BYTES + 1), "payload_too_large"),
        ("execute", b'{"plan_id": "nope"}', "not_found"),
        ("execute", b"{}", "invalid_request"),
    ]
    for key, payload, error in cases:
        with pytest.raises(ServiceError) as exc:
            client.call_raw(key, payload)
        assert exc.value.error == error, (key, payload[:40], exc.value)


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    key=st.sampled_from(
        ["plan", "execute", "recover", "cancel", "enable", "reset", "state", "disable"]
    ),
    payload=st.one_of(
        st.binary(max_size=256),
        st.recursive(
            st.none() | st.booleans() | st.floats() | st.text(max_size=8) | st.integers(),
            lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=6), c, max_size=4),
            max_leaves=12,
        ).map(lambda o: json.dumps(o, allow_nan=True).encode()),
    ),
)
def test_fuzzed_payloads_never_stop_the_service(service, key: str, payload: bytes) -> None:  # type: ignore[no-untyped-def]
    _svc, endpoint = service
    with SaroaClient(endpoint, timeout_s=30.0) as c:
        try:
            raw = c.call_raw(key, payload)
            json.loads(raw)  # a reply is JSON
        except ServiceError as exc:
            assert exc.error != "timeout", exc
        assert c.state().operating_state  # still answering


def connect_when_up(endpoint: str, timeout_s: float = 60.0) -> SaroaClient:
    t_end = time.monotonic() + timeout_s
    while True:
        try:
            c = SaroaClient(endpoint, timeout_s=60.0)
            if c.alive():
                return c
            c.close()
        except RuntimeError:
            if time.monotonic() > t_end:
                raise
        time.sleep(0.2)


def _serve(cfg: Path, log: Path) -> subprocess.Popen[bytes]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "service.cli", "serve", "--config", str(cfg)],
        stdout=log.open("ab"),
        stderr=subprocess.STDOUT,
        env=env,
    )


def _children(pid: int) -> list[int]:
    """Processes whose parent is ``pid`` (from /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def test_kill_9_mid_execution_then_restart(tmp_path: Path) -> None:
    """kill -9 of ``saroa serve`` mid-move: the control process brings the arm to a
    controlled stop along the path and holds it under the monitor (never a limp arm); the
    planning process goes with the service; the restarted service takes the arm over as it
    is (FAULT, latched, holding), journals the killed operation as interrupted, and a
    SIGTERM then stops everything."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = tmp_path / "saroa.toml"
    cfg.write_text(
        f'listen = "{endpoint}"\ndata_dir = "{tmp_path}"\nrecordings_dir = "{tmp_path / "rec"}"\n'
        f'journal_path = "{tmp_path / "journal.jsonl"}"\n'
    )
    log = tmp_path / "serve.log"
    proc = _serve(cfg, log)
    control_pids: list[int] = []
    try:
        with connect_when_up(endpoint) as c:
            assert c.command("enable").ok and c.command("reset").ok
            resp = c.execute(api.ExecuteRequest(plan=goal(FAR)))
            assert resp.accepted, resp.reason
            time.sleep(1.5)
            children = _children(proc.pid)
            control_pids = [p for p in children if "service.control" in _cmdline(p)]
            planning = [p for p in children if "multiprocessing" in _cmdline(p)]
            assert control_pids and planning, [_cmdline(p) for p in children]
            snap = c.state()
            assert snap.operating_state == "BUSY", f"{snap.operating_state}: {snap.reason}"
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(10)
            wait_for(lambda: not c.alive(), 10)  # the liveliness token went with it
            # the planning process does not outlive the service; the control process does
            wait_for(lambda: not any(_alive(p) for p in planning), 15)
            assert all(_alive(p) for p in control_pids)
    finally:
        if proc.poll() is None:
            proc.kill()
    scan = read_journal(tmp_path / "journal.jsonl")
    started = [r for r in scan.records if r["type"] == "operation_start"]
    finished = {r.get("operation_id") for r in scan.records if r["type"] == "operation_result"}
    assert started and started[-1]["operation_id"] not in finished  # it died mid-motion
    killed = started[-1]["operation_id"]
    proc2 = _serve(cfg, log)
    try:
        with connect_when_up(endpoint) as c:
            snap = c.state()
            # taken over: the control process stopped the move along its path and held
            assert snap.operating_state == "FAULT" and snap.fault_latched, snap
            assert "took the arm over" in snap.reason, snap.reason
            assert snap.operation_id is None
            m0 = np.asarray(snap.measured_joints_rad, float)
            time.sleep(0.5)
            m1 = np.asarray(c.state().measured_joints_rad, float)
            np.testing.assert_allclose(m0, m1, atol=1e-4)  # held, not drifting, not limp
            with pytest.raises(ServiceError) as refused:
                c.execute(api.ExecuteRequest(plan=goal(NEAR[0])))
            assert refused.value.error == "faulted"
            reset_or_recover(c)  # the operator takes it from there
            resp, final = c.execute_and_wait(api.ExecuteRequest(plan=goal(NEAR[0])))
            assert resp.accepted, resp.reason
            expect(final, "succeeded")
        proc2.send_signal(signal.SIGTERM)
        assert proc2.wait(30) == 0
    finally:
        if proc2.poll() is None:
            proc2.kill()
    wait_for(lambda: not any(_alive(p) for p in control_pids), 15)
    scan2 = read_journal(tmp_path / "journal.jsonl")
    assert scan2.seq_contiguous and len(scan2.records) > len(scan.records)
    gone = [r for r in scan2.records if r["type"] == "operation_interrupted"]
    assert [r["operation_id"] for r in gone] == [killed], gone
    assert gone[0]["last_progress"] is not None and gone[0]["recording"], gone[0]
    assert scan2.records[-1]["type"] == "shutdown"
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "service.cli",
            "journal",
            "--journal",
            str(tmp_path / "journal.jsonl"),
            "--json",
        ],
        check=False,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    ops = {o["operation_id"]: o for o in json.loads(out.stdout)["operations"]}
    assert ops[killed]["result"] == "interrupted", ops[killed]
