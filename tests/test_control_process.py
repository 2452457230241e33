"""The control process behind its interface: commands and refusals, the quick stop, the
link's abuse, the real-time fallback, and the service's death (kill -9 mid-move: a
controlled stop along the path, the arm held, drives enabled, until a new service takes
over; with no service, the drives' own quick-stop hold). Processes and sockets are real:
the simulated arm runs in its own process on the unixcan bus."""

from __future__ import annotations

import json
import os
import signal
import socket
import struct
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from planning.timing import Trajectory, time_parameterize
from service.control.client import ProcessArmControl
from service.control.interface import (
    ControlConfig,
    EventKind,
    MonitorSpec,
    Outcome,
    ResultCode,
    SegmentSpec,
    ServoSpec,
)
from service.control.server import CMD_SOCKET, control_dir
from service.planning_job import PlanningContext
from tests.rig import control_timing

CTX = PlanningContext.open("bladder")


@pytest.fixture(autouse=True, scope="module")
def _no_control_process_outlives_the_module() -> Iterator[None]:
    """A test that fails before ``close()`` must not leave a control process and a simulated
    arm running at real-time priority (the dead-service tests' own processes are closed by
    their takeover)."""
    yield
    from service.control.client import stop_spawned

    stop_spawned()


PERIOD_S = 0.004
HOME_TIP_MM = np.array([810.0, 0.0, -360.0])
AWAY_TIP_MM = np.array([760.0, 50.0, -345.0])


def move(a: np.ndarray, b: np.ndarray) -> Trajectory:
    tips = a + np.linspace(0.0, 1.0, 60)[:, None] * (b - a)
    q = CTX.kin.ik(tips).q5d_rad
    traj = time_parameterize(q, CTX.robot, CTX.kin, control_period_s=PERIOD_S)
    assert traj.ok, traj.reason
    return traj


TRAJ = move(HOME_TIP_MM, AWAY_TIP_MM)  # about 4.2 s
QDD = np.array([lim.qdd_max_rad_s2 for lim in TRAJ.limits_used])


def spec(segment_id: str, traj: Trajectory = TRAJ) -> SegmentSpec:
    return SegmentSpec(segment_id, traj.q_rad, QDD, traj.control_period_s, traj.qd_rad_s)


def config(run_dir: Path, **kw: object) -> ControlConfig:
    """The test rig's timing profile (``tests/rig.py``) unless ``kw`` sets its own."""
    return ControlConfig(
        run_dir=str(run_dir),
        monitor=MonitorSpec("bladder"),
        rate_hz=1.0 / PERIOD_S,
        q0_rad=tuple(float(v) for v in TRAJ.q_rad[0]),
        **{**control_timing(), **kw},  # type: ignore[arg-type]
    )


def ready(c: ProcessArmControl) -> None:
    assert c.enable().ok
    r = c.reset()
    assert r.ok, r


@pytest.fixture(scope="module")
def arm(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ProcessArmControl]:
    c = ProcessArmControl(config(tmp_path_factory.mktemp("ctl")))
    res = c.start()
    assert res.ok, res
    try:
        yield c
    finally:
        c.close()


SERVICE_THREADS = ("saroa-ctl-accep", "saroa-ctl-conn", "saroa-ctl-finis")  # comm: 15 bytes


def thread_priorities(pid: int) -> list[tuple[str, int]]:
    """(kernel thread name, rt_priority) of every thread of ``pid`` (``/proc``)."""
    out = []
    for task in sorted(Path(f"/proc/{pid}/task").iterdir()):
        stat = (task / "stat").read_text()
        name = stat[stat.index("(") + 1 : stat.rindex(")")]
        fields = stat[stat.rindex(")") + 2 :].split()
        out.append((name, int(fields[37])))  # field 40 of proc(5): rt_priority
    return out


def test_status_reports_the_realtime_policy_in_force(arm: ProcessArmControl) -> None:
    st = arm.status()
    assert st.alive and st.pid == arm.control_pid and st.pid != os.getpid()
    if os.geteuid() == 0:
        assert st.realtime.policy == "SCHED_FIFO" and st.realtime.in_force, st.realtime
        # the kernel agrees: the control process really runs FIFO
        out = subprocess.run(
            ["chrt", "-p", str(st.pid)], capture_output=True, text=True, check=False
        ).stdout
        assert "SCHED_FIFO" in out, out
        # the threads that serve the service run one level below the loop; the SYNC,
        # receive, quick-stop, watchdog and servo threads keep the loop's priority
        # each thread names and demotes itself as it starts: give them the time to run
        t_end = time.monotonic() + 10.0
        threads = thread_priorities(st.pid)
        while time.monotonic() < t_end and not all(
            any(n == want for n, _ in threads) for want in SERVICE_THREADS
        ):
            time.sleep(0.05)
            threads = thread_priorities(st.pid)
        served = {n: p for n, p in threads if n.startswith(SERVICE_THREADS)}
        assert {n for n in served} == set(SERVICE_THREADS), threads
        assert set(served.values()) == {st.realtime.priority - 1}, threads
        loop = [p for n, p in threads if not n.startswith(SERVICE_THREADS)]
        assert len(loop) >= 6 and set(loop) == {st.realtime.priority}, threads
    assert st.realtime.switch_interval_s == pytest.approx(0.0005)
    assert st.control_period_s == pytest.approx(PERIOD_S)


def test_refusals_name_the_reason_and_change_nothing(arm: ProcessArmControl) -> None:
    arm.disable()
    r = arm.start_segment(spec("s-disabled"))
    assert not r.ok and r.code in (ResultCode.NOT_ENABLED, ResultCode.LATCHED), r
    assert arm.enable().ok
    r = arm.start_segment(spec("s-latched"))
    assert r.code is ResultCode.LATCHED and "reset" in r.next_step, r  # comes up latched
    assert arm.reset().ok
    bad = TRAJ.q_rad.copy()
    bad[10, 2] = np.nan
    r = arm.start_segment(SegmentSpec("s-nan", bad, QDD, PERIOD_S))
    assert r.code is ResultCode.BAD_INPUT and "q_rad[10, 2]" in r.reason, r
    r = arm.start_segment(SegmentSpec("s-rate", TRAJ.q_rad, QDD, 0.002))
    assert r.code is ResultCode.BAD_INPUT and "period" in r.reason, r
    r = arm.start_segment(SegmentSpec("bad id!", TRAJ.q_rad, QDD, PERIOD_S))
    assert r.code is ResultCode.BAD_INPUT, r
    far = TRAJ.q_rad.copy()
    far[:, 1] += 0.05
    r = arm.start_segment(SegmentSpec("s-far", far, QDD, PERIOD_S))
    assert r.code is ResultCode.START_MISMATCH and "q2" in r.reason and "0.0100 rad" in r.reason
    assert arm.status().segment_id is None


def test_segment_runs_and_wrong_ids_change_nothing(arm: ProcessArmControl) -> None:
    st = arm.status()
    if st.monitor_latched:
        assert arm.reset().ok
    arm.telemetry()  # drop what came before
    back = move(HOME_TIP_MM, HOME_TIP_MM + np.array([0.0, 12.0, 0.0]))
    r = arm.start_segment(spec("seg-a", back))
    assert r.ok, r
    assert arm.start_segment(spec("seg-b", back)).code is ResultCode.BUSY
    assert arm.pause("seg-x").code is ResultCode.NOT_FOUND
    assert arm.cancel("seg-x").code is ResultCode.NOT_FOUND
    assert arm.configure_monitor(MonitorSpec("cholecystectomy")).code is ResultCode.BUSY
    ev = arm.wait_event(EventKind.SEGMENT_ENDED, back.duration_s + 10, segment_id="seg-a")
    assert ev is not None and ev.outcome is Outcome.SUCCEEDED, ev
    assert ev.summary is not None and ev.summary["trajectory_setpoints_sent"] == back.q_rad.shape[0]
    tel = arm.telemetry()
    mine = tel.segment_id == "seg-a"
    assert tel.torn == 0 and tel.dropped == 0
    # every setpoint of the segment is in the telemetry, in order, one per cycle
    traj_rows = mine & (tel.kind == 1)
    np.testing.assert_allclose(tel.setpoint_rad[traj_rows], back.q_rad)
    assert np.all(np.diff(tel.cycle[mine]) == 1)
    assert np.nanmax(tel.pivot_error_mm[mine]) < 1.0
    # the way back: the arm is at the end of seg-a now
    home = move(HOME_TIP_MM + np.array([0.0, 12.0, 0.0]), HOME_TIP_MM)
    assert arm.start_segment(spec("seg-home", home)).ok
    ev = arm.wait_event(EventKind.SEGMENT_ENDED, home.duration_s + 10, segment_id="seg-home")
    assert ev is not None and ev.outcome is Outcome.SUCCEEDED, ev


def test_quick_stop_never_blocks_latches_and_ends_the_segment(arm: ProcessArmControl) -> None:
    if arm.status().monitor_latched:
        assert arm.reset().ok
    assert arm.sim is not None
    arm.sim.clear_frames()
    assert arm.start_segment(spec("seg-qs")).ok
    time.sleep(1.0)
    t0 = time.monotonic()
    r = arm.quick_stop("\xff not json at all")
    took = time.monotonic() - t0
    assert r.ok
    assert took < 0.5  # one datagram: it does not wait for the control process
    # sent after the quick stop: refused, whatever the race between the two sockets
    again = arm.start_segment(spec("seg-after"))
    assert again.code is ResultCode.LATCHED, again
    ev = arm.wait_event(EventKind.SEGMENT_ENDED, 5.0, segment_id="seg-qs")
    assert ev is not None and ev.outcome is Outcome.CANCELLED, ev
    assert ev.trip is not None and ev.trip["check"] == "emergency_stop", ev.trip
    assert ev.summary is not None and ev.summary["trajectory_setpoints_after_trip"] == 0
    st = arm.status()
    assert st.monitor_latched and st.monitor_cause is not None
    assert st.monitor_cause["check"] == "emergency_stop"
    # on the bus (the arm's own record): no target after the quick stop's SYNC but the held one
    from service.run_job import trajectory_setpoints_after_frames

    assert ev.first_sync_index is not None and ev.trip_cycle is not None
    frames = arm.sim.frames()
    held = _allowed_counts(ev.summary, TRAJ)
    n_after = trajectory_setpoints_after_frames(
        frames, ev.first_sync_index + ev.trip_cycle, (1, 2, 3, 4, 5), held
    )
    assert n_after == 0
    time.sleep(0.5)
    assert set(arm.sim.states()) == {"QUICK STOP ACTIVE"}
    # reset takes it back (the drives are enabled again, the latch cleared)
    r = arm.reset()
    assert r.ok, r


def test_a_servo_follows_datagrams_then_its_deadman_ends_it_and_a_quick_stop_cancels_one(
    arm: ProcessArmControl,
) -> None:
    """servo_target goes out as a datagram (no reply awaited): a 50 Hz stream moves the tip
    10 mm, then the deadman ends the servo (succeeded) within the limits; a malformed and a
    stray datagram change nothing; a quick stop ends a second servo (cancelled, latched)."""
    if arm.status().monitor_latched:
        assert arm.reset().ok
    qd = np.asarray(CTX.robot.qd_max_rad_s)
    qdd = np.asarray(CTX.robot.qdd_max_rad_s2)
    q0 = arm.status().measured_q_rad
    on = CTX.kin.full_config(q0[None, :3])[0]
    if np.max(np.abs(on - q0)) > 5e-4:  # an earlier test's quick stop left it off the port
        r = arm.start_servo(ServoSpec("servo-off", on, qd, qdd, 0.5))
        assert r.code is ResultCode.START_MISMATCH and r.next_step == "send recover", r
        # what recover does: a timed move of the wrist onto the constraint
        align = time_parameterize(
            np.vstack([q0, on]), CTX.robot, CTX.kin, control_period_s=PERIOD_S
        )
        assert align.ok and arm.start_segment(spec("servo-align", align)).ok
        ev = arm.wait_event(EventKind.SEGMENT_ENDED, 10.0, segment_id="servo-align")
        assert ev is not None and ev.outcome is Outcome.SUCCEEDED, ev
        q0 = arm.status().measured_q_rad
    arm.telemetry()
    tip0 = CTX.kin.tip_mm(q0[None, :3])[0]

    def target(dy_mm: float) -> np.ndarray:
        return np.asarray(CTX.kin.ik_one(tip0 + np.array([0.0, dy_mm, 0.0])))

    # a deadman of 0.5 s: this test's own 50 Hz loop shares a loaded machine (the 0.1 s
    # deadman is stepped in tests/test_control_servo.py)
    r = arm.start_servo(ServoSpec("servo-a", target(0.2), qd, qdd, 0.5))
    assert r.ok, r
    assert arm.servo_target("servo-x", target(0.2)).code is ResultCode.NOT_FOUND
    qs = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    servo_sock = str(control_dir(arm.config.run_dir) / "servo.sock")
    qs.sendto(b"SV:\xff garbage", servo_sock)  # dropped, nothing happens
    t0 = time.monotonic()
    sent = 0
    while (t := time.monotonic() - t0) < 1.8:  # the arm's joint accelerations: ~1.2 s
        res = arm.servo_target("servo-a", target(min(10.0 * t / 0.8, 10.0)))
        assert res.ok, (res, arm.events())
        sent += 1
        time.sleep(0.02)
    qs.close()
    ev = arm.wait_event(EventKind.SEGMENT_ENDED, 5.0, segment_id="servo-a")
    assert ev is not None and ev.outcome is Outcome.SUCCEEDED, ev
    assert "deadman" in ev.reason and ev.trip is None, ev
    assert ev.stop_q_rad is not None
    tel = arm.telemetry()
    rows = tel.segment_id == "servo-a"
    sp = tel.setpoint_rad[rows]
    sp = sp[np.all(np.isfinite(sp), axis=1)]
    assert sp.shape[0] > 100
    assert float(np.max(CTX.kin.pivot_error_mm(sp))) < 1e-6  # every setpoint on the constraint
    tip_end = CTX.kin.tip_mm(sp[-1:, :3])[0]
    assert abs(tip_end[1] - tip0[1] - 10.0) < 0.5, tip_end - tip0
    assert arm.servo_target("servo-a", target(10.0)).code is ResultCode.NOT_FOUND
    # a second servo, quick-stopped while it moves
    q1 = arm.status().measured_q_rad
    tip1 = CTX.kin.tip_mm(q1[None, :3])[0]
    back = np.asarray(CTX.kin.ik_one(tip1 - np.array([0.0, 8.0, 0.0])))
    assert arm.start_servo(ServoSpec("servo-b", back, qd, qdd, 0.5)).ok
    for _ in range(10):
        arm.servo_target("servo-b", back)
        time.sleep(0.02)
    assert arm.quick_stop("test: servo").ok
    ev = arm.wait_event(EventKind.SEGMENT_ENDED, 5.0, segment_id="servo-b")
    assert ev is not None and ev.outcome is Outcome.CANCELLED, ev
    assert ev.trip is not None and ev.trip["check"] == "emergency_stop", ev.trip
    assert arm.start_servo(ServoSpec("servo-c", back, qd, qdd, 0.1)).code is ResultCode.LATCHED
    r = arm.reset()
    assert r.ok, r


def _allowed_counts(summary: dict[str, object], traj: Trajectory) -> list[set[int]]:
    """Any target a quick stop may leave on the bus: the last trajectory setpoint sent (held)."""
    from drivers.cia402 import PositionScale

    n = int(summary["trajectory_setpoints_sent"])  # type: ignore[call-overload]
    scale = PositionScale()
    row = traj.q_rad[max(n - 1, 0)]
    return [{scale.rad_to_counts(float(row[j]), quantity="q")} for j in range(5)]


def test_second_service_is_refused_while_the_first_holds_the_link(
    arm: ProcessArmControl,
) -> None:
    other = ProcessArmControl(config(Path(arm.config.run_dir)))
    r = other.start()
    assert not r.ok and r.code is ResultCode.BUSY and "another service" in r.reason, r
    assert arm.status().alive


def test_malformed_link_messages_get_an_answer_and_change_nothing(
    arm: ProcessArmControl,
) -> None:
    path = str(control_dir(arm.config.run_dir) / CMD_SOCKET)
    for payload in (
        struct.pack(">II", 5, 0) + b"\xff\xfe{}x",  # not JSON
        struct.pack(">II", 2, 0) + b"[]",  # not an object
        struct.pack(">II", 1 << 30, 0),  # beyond the bound: refused before reading it
        _framed({"op": "hello", "arrays": [["x", "<f8", [2]]]}, b"\0" * 8),  # blob too short
    ):
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.settimeout(5.0)
        s.connect(path)
        s.sendall(payload)
        head = s.recv(8)
        n_js, _ = struct.unpack(">II", head)
        reply = json.loads(s.recv(n_js))
        assert reply["ok"] is False and reply["code"] == "bad_input", reply
        s.close()
    # not attached: commands are refused
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(5.0)
    s.connect(path)
    body = json.dumps({"op": "start_segment"}).encode()
    s.sendall(struct.pack(">II", len(body), 0) + body)
    n_js, _ = struct.unpack(">II", s.recv(8))
    assert json.loads(s.recv(n_js))["code"] == "link"
    s.close()
    assert arm.status().alive and arm.status().segment_id is None


def _framed(header: dict[str, object], blob: bytes) -> bytes:
    js = json.dumps(header).encode()
    return struct.pack(">II", len(js), len(blob)) + js + blob


SERVICE = textwrap.dedent(
    """
    import sys, time, numpy as np
    from tests.test_control_process import TRAJ, config, spec, ready
    from service.control.client import ProcessArmControl
    from pathlib import Path
    c = ProcessArmControl(config(Path(sys.argv[1]), orphan_hold_s=float(sys.argv[3])))
    r = c.start()
    assert r.ok, r
    ready(c)
    if sys.argv[2] == "move":
        assert c.start_segment(spec("doomed")).ok
    print("going", flush=True)
    time.sleep(120)
    """
)


def _service(run_dir: Path, what: str, orphan_hold_s: float) -> subprocess.Popen[str]:
    p = subprocess.Popen(
        [sys.executable, "-c", SERVICE, str(run_dir), what, str(orphan_hold_s)],
        stdout=subprocess.PIPE,
        text=True,
        cwd=Path(__file__).resolve().parents[1],
    )
    assert p.stdout is not None
    line = p.stdout.readline()
    assert line.strip() == "going", line
    return p


def test_kill_9_of_the_service_mid_move_stops_along_the_path_and_holds(tmp_path: Path) -> None:
    """The service dies (SIGKILL) 1.2 s into a 4.2 s move. The control process stops the
    arm along the path (a controlled stop, not the drives' quick stop), holds it with the
    drives enabled under the monitor (latched: service link), and a restarted service with
    the same run directory takes it over, learns what happened, and can reset and move."""
    svc = _service(tmp_path, "move", 30.0)
    try:
        time.sleep(1.2)
        svc.send_signal(signal.SIGKILL)
        svc.wait(5)
        time.sleep(2.5)  # the ramp (well under a second) and the settling
        c = ProcessArmControl(config(tmp_path))
        r = c.start()
        assert r.ok and c.took_over, r
        try:
            evs = c.events() + [
                e for e in [c.wait_event(EventKind.SEGMENT_ENDED, 5.0, segment_id="doomed")] if e
            ]
            ended = [e for e in evs if e.kind is EventKind.SEGMENT_ENDED]
            assert ended, evs
            ev = ended[0]
            assert ev.outcome is Outcome.STOPPED_BY_SAFETY, ev
            assert "service link lost" in ev.reason, ev.reason
            assert ev.trip is not None and ev.trip["check"] == "service_link"
            assert ev.summary is not None
            assert ev.summary["stop_ramp_setpoints"] > 0  # along the path, not a quick stop
            assert ev.summary["trajectory_setpoints_after_trip"] == 0
            n = TRAJ.q_rad.shape[0]
            assert 0 < ev.summary["trajectory_setpoints_sent"] < n  # mid-move
            st = c.status()
            # never a limp arm: every drive powered and holding at rest (the streamer ends
            # every safety stop with the drives' quick stop once at rest: QUICK STOP
            # ACTIVE, position held under power), the monitor watching (latched)
            assert set(st.drive_states) == {"QUICK STOP ACTIVE"}, st.drive_states
            assert not st.drive_fault or "QUICK" in st.drive_reason.upper(), st.drive_reason
            assert st.monitor_latched and st.monitor_cause is not None
            assert st.monitor_cause["check"] == "service_link"
            assert st.at_rest and st.link_orphaned_s > 2.0
            # it rests where the ramp along the path ended: on the pivot, on the path
            assert ev.stop_q_rad is not None
            np.testing.assert_allclose(st.measured_q_rad, ev.stop_q_rad, atol=2e-3)
            assert st.pivot_error_mm < 0.5
            d = np.linalg.norm(TRAJ.q_rad - ev.stop_q_rad, axis=1).min()
            assert d < 2e-3  # a point of the planned path
            assert c.sim is not None and set(c.sim.states()) == {"QUICK STOP ACTIVE"}
            # the new service can work with it: reset enables the drives again
            r = c.reset()
            assert r.ok, r
            assert set(c.sim.states()) == {"OPERATION ENABLED"}
        finally:
            c.close()
    finally:
        if svc.poll() is None:
            svc.kill()


def test_without_a_service_the_drives_are_left_quick_stopped_not_limp(tmp_path: Path) -> None:
    """With no service taking over within the orphan hold (1 s here, 30 s by default) the
    control process commands the drives' quick stop: they hold under power."""
    svc = _service(tmp_path, "hold", 1.0)
    try:
        svc.send_signal(signal.SIGKILL)
        svc.wait(5)
        time.sleep(2.5)
        c = ProcessArmControl(config(tmp_path))
        assert c.start().ok and c.took_over
        try:
            kinds = [e.kind for e in c.events()]
            assert EventKind.LINK_LOST in kinds and EventKind.ORPHAN_QUICK_STOP in kinds, kinds
            assert c.sim is not None and set(c.sim.states()) == {"QUICK STOP ACTIVE"}
            st = c.status()
            assert st.monitor_latched and st.monitor_cause is not None
            assert st.monitor_cause["check"] in ("service_link", "emergency_stop")
        finally:
            c.close()
    finally:
        if svc.poll() is None:
            svc.kill()


RT_PROBE = textwrap.dedent(
    """
    import ctypes, json, os, resource
    # a process without the privileges real time needs: CAP_SYS_NICE (23) and CAP_IPC_LOCK
    # (14) dropped (capset, _LINUX_CAPABILITY_VERSION_3), RLIMIT_RTPRIO 0, 1 MiB RLIMIT_MEMLOCK
    resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
    resource.setrlimit(resource.RLIMIT_MEMLOCK, (1 << 20, 1 << 20))
    libc = ctypes.CDLL(None, use_errno=True)
    hdr = (ctypes.c_uint32 * 2)(0x20080522, 0)
    data = (ctypes.c_uint32 * 6)()
    assert libc.syscall(125, hdr, data) == 0  # capget
    drop = ~((1 << 23) | (1 << 14)) & 0xFFFFFFFF
    data[0] &= drop; data[1] &= drop; data[2] &= drop  # effective, permitted, inheritable
    assert libc.syscall(126, hdr, data) == 0, ctypes.get_errno()  # capset
    from service.control.realtime import apply_realtime, current_policy
    st = apply_realtime(requested=True, priority=20)
    print(json.dumps({**st.to_json(), "kernel": current_policy()[0]}))
    """
)


@pytest.mark.skipif(
    os.geteuid() != 0 or os.uname().machine != "x86_64",
    reason="drops root's capabilities with the x86-64 capset syscall",
)
def test_realtime_fallback_is_reported_not_fatal() -> None:
    out = subprocess.run(
        [sys.executable, "-c", RT_PROBE],
        capture_output=True,
        text=True,
        check=True,
        cwd=Path(__file__).resolve().parents[1],
    )
    st = json.loads(out.stdout)
    assert st["policy"] == "SCHED_OTHER" and st["kernel"] == "SCHED_OTHER", st
    assert "sched_setscheduler SCHED_FIFO 20" in st["fallback_reason"], st
    assert "running SCHED_OTHER nice" in st["fallback_reason"]
    assert "mlockall" in st["fallback_reason"] and not st["mlocked"], st
    assert st["requested"].startswith("SCHED_FIFO 20")
