"""The rerun recording of an operation: a simulated operation (real plan and TOPPRA timing,
a simulated arm, an emergency stop) recorded as the service's telemetry thread records it,
read back with rerun's CLI and Python reader; the blueprint, one row per control cycle, the
post-stop rows, both timelines, the arm's kinematics, best-effort failure and its report,
and the web viewer on loopback."""

from __future__ import annotations

import json
import logging
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from datetime import datetime, tzinfo
from pathlib import Path

import numpy as np
import psutil
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planning.cspace import map_boundary
from planning.kinematics import SaroaKinematics
from planning.planner import make_planner
from planning.robot import load_robot
from planning.scene import load_builtin_scene
from service.recording import (
    CYCLE_ENTITY,
    MONOTONIC_TIMELINE,
    TIMELINE,
    VIEW_NAMES,
    OperationRecorder,
    RecordingState,
    RecordingStatus,
    arm_poses,
    check_recording,
    ellipsoid_mesh,
    ellipsoid_wireframe,
    footer_state,
    icosphere,
    open_viewer,
    read_events,
    read_series,
    rerun_cli,
    serve_web,
)
from service.recording import recorder as recorder_module
from service.recording import viewer as viewer_module
from service.recording.layout import CLEARANCE_PERIOD_S
from service.recording.sample import POST_STOP_S, SampleOperation, record_sample_operation

STARTED_S = 1000.0  # the sample's operation start on the monotonic clock


@pytest.fixture(scope="module")
def estop(tmp_path_factory: pytest.TempPathFactory) -> SampleOperation:
    """A bladder move stopped by an emergency stop at 60 % of its trajectory, 250 Hz."""
    return record_sample_operation(
        tmp_path_factory.mktemp("estop"), stop_at=0.6, started_s=STARTED_S
    )


@pytest.fixture(scope="module")
def estop_summary(estop: SampleOperation):
    return check_recording(estop.path)


def _kin(scene: str = "bladder") -> SaroaKinematics:
    return SaroaKinematics(load_robot(), load_builtin_scene(scene).setup)


# --------------------------------------------------------------------------- the recording
def test_the_recording_is_complete_and_carries_the_blueprint_in_a_fixed_order(
    estop: SampleOperation, estop_summary
) -> None:
    # failed before: the old recorder sent no blueprint (rerun's default grid)
    assert estop.report.state is RecordingState.OK, estop.report.reason
    assert estop_summary.ok, estop_summary.reason
    assert estop_summary.blueprint_views == VIEW_NAMES
    assert VIEW_NAMES[:3] == ("patient (mm)", "arm (mm)", "joint space q1-q3 (rad)")
    with OperationRecorder(estop.path.parent, "again", strict=True) as other:
        other.log_operating_state(0.0, "idle", "nothing else")
    assert check_recording(other.path).blueprint_views == VIEW_NAMES  # stable between files


def test_every_control_cycle_is_one_row_of_the_forceps_and_the_arm(
    estop: SampleOperation, estop_summary
) -> None:
    # failed before: no forceps and no arm at all, and every 5th cycle of the time series
    n = estop.t_s.shape[0]
    rows = estop_summary.rows_per_entity
    for entity in (
        CYCLE_ENTITY,
        "patient/forceps/tip",
        "patient/tip_trail",
        "patient/pivot_error",
        "patient/arm/links",
        "patient/arm/joints",
        "joint_space/measured",
        "cycle/pivot_error_mm",
        "cycle/tracking_error_rad",
        "joints/q1",
        "joints/q5",
    ):
        assert rows[entity] == n, entity
    assert estop.report.n_cycles == n
    forceps = read_series(estop.path, [CYCLE_ENTITY], component="LineStrips3D:strips")[CYCLE_ENTITY]
    assert np.allclose(forceps.t_s, estop.t_s - STARTED_S)
    poses = arm_poses(_kin(), estop.measured_rad)
    assert np.allclose(forceps.values, poses.wrist_mm, atol=1e-3)  # the strip starts at j5


def test_rows_continue_after_the_emergency_stop_with_the_pivot_error_it_left(
    estop: SampleOperation,
) -> None:
    # failed before: recording stopped at the stop; the error a quick stop leaves never appeared
    assert estop.stop_t_s is not None
    series = read_series(estop.path, ["cycle/pivot_error_mm", CYCLE_ENTITY])
    t = series["cycle/pivot_error_mm"].t_s
    after = t >= estop.stop_t_s - 1e-9  # the first quick-stop cycle starts at the stop
    assert after.sum() == (estop.kind != 1).sum()
    assert t[-1] - estop.stop_t_s >= POST_STOP_S
    assert series[CYCLE_ENTITY].t_s[-1] == pytest.approx(t[-1])
    rest = series["cycle/pivot_error_mm"].values[-1, 0]
    assert rest == pytest.approx(estop.pivot_error_mm[-1])
    assert rest > 0.05  # the quick stop braked each joint on its own ramp: off the port
    assert estop.pivot_error_mm[estop.n_trajectory - 1] < 1e-3  # on the pivot before it
    phases = [text for _, text in read_events(estop.path, "events/phase")]
    assert phases == ["phase: trajectory", "phase: none (quick stop)", "phase: idle"]
    safety = read_events(estop.path, "events/safety")
    assert safety[0][0] == pytest.approx(estop.stop_t_s)


def test_rows_are_on_both_timelines_one_clock(estop: SampleOperation, estop_summary) -> None:
    # failed before: only op_time; a message's monotonic t_s could not be lined up
    assert {TIMELINE, MONOTONIC_TIMELINE} <= set(estop_summary.timelines)
    op = read_series(estop.path, ["cycle/pivot_error_mm"], timeline=TIMELINE)
    mono = read_series(estop.path, ["cycle/pivot_error_mm"], timeline=MONOTONIC_TIMELINE)
    d = mono["cycle/pivot_error_mm"].t_s - op["cycle/pivot_error_mm"].t_s
    assert np.allclose(d, STARTED_S, atol=1e-6)
    lo, hi = estop_summary.time_range_s[MONOTONIC_TIMELINE]
    end = max(estop.t_s[-1], STARTED_S + estop.duration_s)  # the cycles, or the whole plan
    assert lo == pytest.approx(STARTED_S) and hi == pytest.approx(end)


def test_planned_setpoint_and_measured_per_joint_and_the_limit_lines(
    estop: SampleOperation,
) -> None:
    names = [f"joints/q{j}" for j in range(1, 6)] + [f"joints/q{j}/planned" for j in range(1, 6)]
    names += ["cycle/pivot_error_mm/limits", "cycle/clearance_mm/limits"]
    series = read_series(estop.path, names)
    sp = series["joints/q2"].values[:, 0]
    assert np.array_equal(np.isnan(sp), np.isnan(estop.setpoint_rad[:, 1]))  # NaN kept: none sent
    assert np.allclose(series["joints/q4"].values[:, 1], estop.measured_rad[:, 3])
    planned = series["joints/q1/planned"]
    assert planned.t_s[-1] == pytest.approx(estop.duration_s)  # the whole plan, in time
    for key, values in (("pivot_error_mm", (2.0, 1.0)), ("clearance_mm", (2.0, 5.0))):
        lim = series[f"cycle/{key}/limits"]
        assert np.all(lim.values == values)  # (hard limit, warning), SafetyLimits()
        assert lim.t_s[0] == 0.0 and lim.t_s[-1] == pytest.approx(estop.t_s[-1] - STARTED_S)
        assert lim.t_s.shape[0] <= estop.t_s[-1] - STARTED_S + 2  # a row a second, not a cycle


def test_exact_clearance_is_sampled_at_most_once_per_period(estop: SampleOperation) -> None:
    s = read_series(estop.path, ["cycle/clearance_mm/bladder", "cycle/clearance_mm/cavity"])
    t = s["cycle/clearance_mm/bladder"].t_s
    assert np.all(np.diff(np.floor(t / CLEARANCE_PERIOD_S)) >= 1)
    span = estop.t_s[-1] - estop.t_s[0]
    assert t.shape[0] >= 0.5 * span / CLEARANCE_PERIOD_S
    assert np.all(s["cycle/clearance_mm/bladder"].values > 2.0)  # the plan keeps clear


def test_rerun_rrd_print_shows_the_blueprint_and_one_forceps_row_per_cycle(
    estop: SampleOperation,
) -> None:
    # the acceptance check, with rerun's own CLI
    out = subprocess.run(
        [*rerun_cli(), "rrd", "print", str(estop.path)],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    ).stdout
    assert "Blueprint" in out
    rows = [  # the per-cycle chunks (the static one carries the styling, not strips)
        int(m.group(1))
        for m in re.finditer(
            r"with (\d+) rows .* - /patient/forceps - data columns: \[[^\]]*strips", out
        )
    ]
    assert sum(rows) == estop.t_s.shape[0]


# --------------------------------------------------------------------------- kinematics
@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-1.5, 1.5), min_size=5, max_size=5))
def test_the_drawn_arm_is_the_planners_kinematics(q: list[float]) -> None:
    kin = _kin()
    qa = np.asarray([q])
    p = arm_poses(kin, qa)
    tip, wrist, d = kin.forward5(qa)
    assert np.allclose(p.tip_mm, tip) and np.allclose(p.wrist_mm, wrist)
    assert np.allclose(p.links_mm[:, -1], wrist) and np.allclose(p.links_mm[:, 0], kin.shoulder_mm)
    assert np.allclose(np.linalg.norm(p.links_mm[:, 1] - p.links_mm[:, 0], axis=1), kin.l2_mm)
    assert np.allclose(p.pivot_error_mm, kin.pivot_error_mm(qa))
    assert np.allclose(np.cross(p.axis_point_mm - p.wrist_mm, d), 0.0, atol=1e-6)  # on the axis


def test_on_the_constraint_the_forceps_passes_through_the_port() -> None:
    kin = _kin()
    q = kin.full_config(np.array([[1.4, 0.6, -0.85], [1.5, 0.7, -0.9]]))
    p = arm_poses(kin, q)
    assert np.allclose(p.axis_point_mm, kin.port_mm, atol=1e-6)
    assert np.all(p.pivot_error_mm < 1e-6)


# --------------------------------------------------------------------------- the batch API
def _batch(n: int, t0: float = STARTED_S) -> dict[str, np.ndarray]:
    q = np.tile(_kin().full_config(np.array([[1.4, 0.6, -0.85]])), (n, 1))
    return {
        "t_s": t0 + np.arange(n) * 0.004,
        "setpoint_rad": q,
        "measured_rad": q + 1e-4,
        "pivot_error_mm": np.full(n, 0.01),
        "clearance_mm": np.r_[np.full(n - 2, np.inf), 4.0, 3.5],
        "kind": np.ones(n, dtype=np.int8),
    }


def test_log_cycles_checks_shapes_and_counts_without_raising(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.WARNING, logger="service.recording"):
        rec = OperationRecorder(tmp_path, "bad", started_s=STARTED_S, kinematics=_kin())
        good = _batch(10)
        assert rec.log_cycles(**good) == 10
        for key, bad in (
            ("setpoint_rad", np.zeros((10, 4))),
            ("kind", np.full(10, 0.5)),
            ("t_s", good["t_s"][::-1].copy()),
            ("pivot_error_mm", np.zeros(9)),
        ):
            assert rec.log_cycles(**{**good, key: bad}) == 0
        report = rec.close()
    assert rec.error_counts == {"log_cycles": 4}
    assert sum("rerun recording" in m for m in caplog.messages) == 1  # once per kind
    assert report.state is RecordingState.DEGRADED and report.n_cycles == 10
    assert (
        "4 log_cycles calls failed" in report.reason
        and "setpoint_rad shape (10, 4)" in report.reason
    )
    assert check_recording(rec.path).rows_per_entity[CYCLE_ENTITY] == 10
    strict = OperationRecorder(tmp_path, "strict", started_s=STARTED_S, strict=True)
    with pytest.raises(ValueError, match="kind dtype float64: expected int8 phase codes"):
        strict.log_cycles(**{**good, "kind": np.full(10, 0.5)})
    assert strict.log_cycles(**{**good, "kind": np.full(10, 9, dtype=np.int8)}) == 10
    strict.close()
    assert read_events(strict.path, "events/phase") == [(0.0, "phase: kind 9 (unknown)")]
    strict = OperationRecorder(tmp_path, "strict2", started_s=STARTED_S, strict=True)
    with pytest.raises(ValueError, match="roadmap space 'cartesian'"):
        strict.log_roadmap(np.zeros((2, 3)), [[0, 1]], space="cartesian")  # type: ignore[arg-type]
    strict.close()


def test_a_recorder_without_kinematics_records_the_time_series_only(tmp_path: Path) -> None:
    with OperationRecorder(tmp_path, "plain", started_s=STARTED_S, strict=True) as rec:
        rec.log_cycles(**_batch(20))
    s = check_recording(rec.path)
    assert s.rows_per_entity["cycle/pivot_error_mm"] == 20
    assert s.rows_per_entity["cycle/clearance_mm/monitor"] == 2  # only the finite ones
    assert s.rows_per_entity.get(CYCLE_ENTITY, 0) == 0  # no arm without its kinematics


def test_a_start_given_after_opening_puts_every_row_on_both_timelines(tmp_path: Path) -> None:
    # the service opens the recording while it prepares the operation, before it is accepted
    rec = OperationRecorder(tmp_path, "late", kinematics=_kin(), strict=True)
    rec.log_scene(load_builtin_scene("bladder"))  # static: no clock needed
    rec.set_started(STARTED_S)
    assert rec.log_cycles(**_batch(12)) == 12
    rec.log_operating_state(STARTED_S + 0.5, "BUSY", "executing late")
    with pytest.raises(ValueError, match=r"started_s is already 1000.0 s"):
        rec.set_started(STARTED_S + 1.0)
    report = rec.close()
    assert report.n_cycles == 12 and rec.error_counts == {"set_started": 1}  # the refusal
    s = check_recording(rec.path)
    assert s.ok and {TIMELINE, MONOTONIC_TIMELINE} <= set(s.timelines)
    assert s.time_range_s[TIMELINE][0] == pytest.approx(0.0)
    assert s.time_range_s[MONOTONIC_TIMELINE][0] == pytest.approx(STARTED_S)
    assert read_events(rec.path, "events/operating_state") == [(0.5, "BUSY: executing late")]
    # one recording, one clock: no start once rows went on op_time alone; not strict: counted
    legacy = OperationRecorder(tmp_path, "legacy-late")
    legacy.log_operating_state(0.2, "BUSY", "on op_time")
    legacy.set_started(STARTED_S)
    assert legacy.started_s is None and legacy.error_counts == {"set_started": 1}
    bad = OperationRecorder(tmp_path, "nan-start")
    bad.set_started(float("nan"))
    assert bad.started_s is None and "must be finite" in bad.errors[0]
    for r in (legacy, bad):
        r.close()


def test_the_per_call_interface_records_every_call_spread_over_later_calls(
    tmp_path: Path,
) -> None:
    kin = _kin()
    rec = OperationRecorder(tmp_path, "legacy", kinematics=kin, strict=True, cycle_flush_every=8)
    b = _batch(30, t0=0.0)  # legacy clock: seconds since the start
    for k in range(30):
        rec.log_cycle(
            float(b["t_s"][k]), b["setpoint_rad"][k], b["measured_rad"][k], 0.01, float("inf")
        )
    assert len(rec._pending) > 0  # a batch is still being sent, piece by piece
    report = rec.close()
    assert report.ok and report.n_cycles == 30
    s = check_recording(rec.path)
    assert s.rows_per_entity[CYCLE_ENTITY] == 30 and MONOTONIC_TIMELINE not in s.timelines


def test_a_full_bladder_recording_keeps_the_plan_and_roadmap(tmp_path: Path) -> None:
    scene = load_builtin_scene("bladder")
    kin = SaroaKinematics(load_robot(), scene.setup)
    planner = make_planner("joint", kin, scene)
    planner.build()
    plan = planner.plan(np.array(scene.spec.default_start_mm), np.array(scene.spec.default_goal_mm))
    with OperationRecorder(tmp_path, "op-1", kinematics=kin, strict=True) as rec:
        rec.log_scene(scene, map_boundary(scene, kin, 2000))
        rec.log_roadmap(planner.roadmap.nodes, planner.roadmap.edges, space="joint")
        rec.log_roadmap(
            plan.tip_mm, np.stack([np.arange(10), np.arange(1, 11)], 1), space="position"
        )
        rec.log_plan(plan)
        rec.log_operating_state(0.0, "BUSY", "op-1")
    s = check_recording(rec.path)
    assert s.ok, s.reason
    assert {
        "patient/scene/cavity",
        "patient/scene/bladder",
        "patient/scene/port",
        "patient/roadmap",
        "patient/plan/tip_path",
        "patient/plan/start",
        "patient/plan/goal",
        "patient/arm/column",
        "joint_space/boundary/points",
        "joint_space/limits",
        "joint_space/plan/path",
        "plan/status",
    } <= set(s.entity_paths)
    assert {"LineStrips3D:strips", "Mesh3D:vertex_positions", "TextLog:text"} <= set(s.components)


# --------------------------------------------------------------------------- failure
def test_a_recording_that_was_not_closed_or_was_cut_reads_without_its_footer(
    estop: SampleOperation, tmp_path: Path
) -> None:
    data = estop.path.read_bytes()
    open_ = tmp_path / "open.rrd"
    rec = OperationRecorder(tmp_path, "killed", started_s=STARTED_S, strict=True)
    rec.log_cycles(**_batch(5))
    rec.flush()
    assert rec.path is not None
    open_.write_bytes(rec.path.read_bytes())  # what a SIGKILL leaves: flushed bytes, no footer
    rec.close()
    assert footer_state(open_)[0] == "no_footer"
    s = check_recording(open_)
    assert s.status is RecordingStatus.NO_FOOTER and s.rows_per_entity["cycle/pivot_error_mm"] == 5

    torn = tmp_path / "torn.rrd"
    torn.write_bytes(data[: len(data) // 2])  # cut inside a message
    state, why = footer_state(torn)
    assert state == "torn" and "ends inside a message" in why
    s = check_recording(torn)
    assert s.status is RecordingStatus.NO_FOOTER and s.readable and not s.ok
    assert 0 < s.lost_bytes < len(data) // 2
    assert 0 < s.rows_per_entity[CYCLE_ENTITY] < estop.t_s.shape[0]


def test_check_recording_on_missing_empty_and_garbage_files(tmp_path: Path) -> None:
    assert check_recording(tmp_path / "nope.rrd").status is RecordingStatus.MISSING
    for name, data in (("empty.rrd", b""), ("junk.rrd", b"not a recording\n")):
        f = tmp_path / name
        f.write_bytes(data)
        s = check_recording(f)
        assert s.status is RecordingStatus.UNREADABLE and not s.readable
        assert name in s.reason


def test_a_full_disk_is_reported_as_a_truncated_recording(tmp_path: Path) -> None:
    # issue 9 finding 7: the final result named a truncated file with no reason
    code = textwrap.dedent(
        f"""
        import json, resource, signal, numpy as np
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # writes fail with EFBIG instead
        from service.recording import OperationRecorder
        from tests.test_recording import _batch
        rec = OperationRecorder({str(tmp_path)!r}, "full", started_s=1000.0)
        rec.flush()
        limit = rec.path.stat().st_size + 40_000
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))  # the disk fills here
        for k in range(12):
            rec.log_cycles(**_batch(250, t0=1000.0 + k))
        print(json.dumps({{**rec.close().to_json(), "limit": limit}}))
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=Path(__file__).resolve().parents[1],
        check=True,
    )
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report["state"] == "truncated", report
    assert "truncated" in report["reason"] and report["path"].endswith("-full.rrd")
    assert report["size_bytes"] <= report["limit"]


def test_unwritable_out_dir_does_not_raise_and_reports(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    with caplog.at_level(logging.WARNING, logger="service.recording"):
        rec = OperationRecorder(blocker / "recordings", "op-1", started_s=STARTED_S)
        assert rec.log_cycles(**_batch(3)) == 0
        rec.log_cycle(0.0, np.zeros(5), np.zeros(5), 0.0, 10.0)
        rec.log_safety_event(STARTED_S, "still fine")
        report = rec.close()
    assert not rec.enabled and rec.path is None
    assert report.state is RecordingState.FAILED and report.path is None
    assert report.reason.startswith("no recording: open: ") and "a_file" in report.reason
    assert rec.error_counts == {"open": 1}
    assert sum("rerun recording" in m for m in caplog.messages) == 1
    with pytest.raises(OSError):
        OperationRecorder(blocker / "recordings", "op-1", strict=True)


def test_a_recorder_never_closed_warns(tmp_path: Path) -> None:
    rec = OperationRecorder(tmp_path, "forgotten", strict=True)
    with pytest.warns(ResourceWarning, match="never closed"):
        rec.__del__()
    assert rec.close().ok and rec.close() == rec.report()  # idempotent, the same report


# --------------------------------------------------------------------------- file names
def test_two_recorders_with_the_same_operation_id_write_two_files(tmp_path: Path) -> None:
    a = OperationRecorder(tmp_path, "op/7 again", strict=True)
    b = OperationRecorder(tmp_path, "op/7 again", strict=True)
    for r in (a, b):
        r.log_operating_state(0.0, "idle", "test")
        r.close()
    assert a.path is not None and b.path is not None and a.path != b.path
    assert a.path.name.endswith("-op_7_again.rrd")
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([a.path.name, b.path.name])
    assert check_recording(a.path).ok and check_recording(b.path).ok


def test_a_taken_name_gets_a_suffix_and_is_never_overwritten(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    class FrozenClock(datetime):
        @classmethod
        def now(cls, tz: tzinfo | None = None) -> FrozenClock:
            return cls(2026, 12, 13, 9, 30, 0, 123456, tzinfo=tz)

    monkeypatch.setattr(recorder_module, "datetime", FrozenClock)
    stem = "20261213T093000.123456Z-op-9"
    (tmp_path / f"{stem}.rrd").write_bytes(b"precious")
    a = OperationRecorder(tmp_path, "op-9", strict=True)
    b = OperationRecorder(tmp_path, "op-9", strict=True)
    a.close()
    b.close()
    assert a.path == tmp_path / f"{stem}-1.rrd" and b.path == tmp_path / f"{stem}-2.rrd"
    assert (tmp_path / f"{stem}.rrd").read_bytes() == b"precious"
    assert check_recording(b.path).ok


# --------------------------------------------------------------------------- viewers
def test_open_viewer_spawns_the_rerun_cli_on_the_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls: list[list[str]] = []
    monkeypatch.setattr(
        viewer_module.subprocess, "Popen", lambda args, **kw: calls.append(list(args)) or "proc"
    )
    f = tmp_path / "x.rrd"
    with pytest.raises(FileNotFoundError, match="no such file"):
        open_viewer(f)
    f.write_bytes(b"")
    assert open_viewer(f) == "proc"
    assert calls == [[*rerun_cli(), str(f)]]
    assert Path(rerun_cli()[0]).parent == Path(sys.executable).parent


def _listening(pid: int) -> set[tuple[str, int]]:
    procs = [psutil.Process(pid), *psutil.Process(pid).children(recursive=True)]
    out: set[tuple[str, int]] = set()
    for p in procs:
        for c in p.net_connections(kind="inet"):
            if c.status == psutil.CONN_LISTEN:
                out.add((c.laddr.ip, c.laddr.port))
    return out


def test_serve_web_listens_on_loopback_only(estop: SampleOperation) -> None:
    with serve_web(estop.path) as server:
        listening = _listening(server.process.pid)
        assert {ip for ip, _ in listening} == {"127.0.0.1"}
        ports = {port for _, port in listening}
        assert int(server.http_addr.rsplit(":", 1)[1]) in ports
        assert int(server.grpc_addr.rsplit(":", 1)[1]) in ports
        assert server.url.startswith(f"http://{server.http_addr}?url=")
        served = server.served  # a copy with its chunks compacted, same rows and blueprint
        assert served is not None and served != estop.path and served.is_file()
        copy = check_recording(served)
        assert copy.n_chunks < check_recording(estop.path).n_chunks
        assert copy.rows_per_entity[CYCLE_ENTITY] == estop.t_s.shape[0]
        assert copy.blueprint_views == VIEW_NAMES
    assert server.process.poll() is not None and not served.exists()


def test_saroa_replay_web_serves_on_loopback_and_stops_on_sigterm(
    estop: SampleOperation,
) -> None:
    # failed before: `replay` had no --web (it opened a native viewer on 0.0.0.0:9876)
    saroa = Path(sys.executable).parent / "saroa"
    proc = subprocess.Popen(
        [str(saroa), "replay", str(estop.path), "--web"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline()
        url = proc.stdout.readline().strip()
        assert "(loopback only)" in first and url.startswith("http://127.0.0.1:")
        deadline = time.monotonic() + 30
        listening: set[tuple[str, int]] = set()
        while time.monotonic() < deadline and len(listening) < 2:
            listening = _listening(proc.pid)
            time.sleep(0.2)
        assert len(listening) >= 2 and {ip for ip, _ in listening} == {"127.0.0.1"}
        children = psutil.Process(proc.pid).children(recursive=True)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(15) == 0
        _, alive = psutil.wait_procs(children, timeout=10)
        assert not alive
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_saroa_replay_check_summarises_the_recording(estop: SampleOperation) -> None:
    saroa = Path(sys.executable).parent / "saroa"
    out = subprocess.run(
        [str(saroa), "replay", str(estop.path), "--check"],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
        env={**os.environ},
    ).stdout
    assert out.startswith("ok: verified")
    assert f"cycles {estop.t_s.shape[0]}" in out
    assert "blueprint: patient (mm), arm (mm)" in out


# --------------------------------------------------------------------------- geometry
def test_icosphere_is_a_closed_outward_unit_sphere() -> None:
    for n in range(4):
        v, f = icosphere(n)
        assert v.shape == (10 * 4**n + 2, 3) and f.shape == (20 * 4**n, 3)
        assert np.allclose(np.linalg.norm(v, axis=1), 1.0)
        edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        uniq, counts = np.unique(edges, axis=0, return_counts=True)
        assert np.all(counts == 2)  # watertight: every edge shared by two faces
        assert v.shape[0] - uniq.shape[0] + f.shape[0] == 2  # Euler characteristic
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        normal = np.cross(b - a, c - a)
        assert np.all(np.einsum("ij,ij->i", normal, a + b + c) > 0)  # outward


def test_ellipsoid_mesh_and_wireframe_lie_on_the_ellipsoid() -> None:
    c, r = np.array([750.0, 0.0, -450.0]), np.array([75.0, 60.0, 40.0])
    v, _, n = ellipsoid_mesh(c, r, 2)
    assert np.allclose(np.sum(((v - c) / r) ** 2, axis=1), 1.0)
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
    assert np.all(np.einsum("ij,ij->i", n, v - c) > 0)
    assert v[:, 2].min() == pytest.approx(-490.0) and v[:, 0].max() == pytest.approx(825.0)
    rings = ellipsoid_wireframe(c, r, n_latitudes=5, n_longitudes=8, samples=32)
    assert len(rings) == 13 and all(ring.shape == (33, 3) for ring in rings)
    pts = np.concatenate(rings)
    assert np.allclose(np.sum(((pts - c) / r) ** 2, axis=1), 1.0)
    assert np.allclose(rings[0][0], rings[0][-1])  # latitude rings are closed
    with pytest.raises(ValueError, match="samples = 2"):
        ellipsoid_wireframe(c, r, samples=2)
