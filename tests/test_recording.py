"""The rerun recording of an operation: a full bladder recording checked with the rerun CLI,
unique file names, best-effort failure, and the icosphere."""

from __future__ import annotations

import logging
import sys
import time
from datetime import datetime, tzinfo
from pathlib import Path

import numpy as np
import pytest

from planning.cspace import map_boundary
from planning.kinematics import SaroaKinematics
from planning.planner import PlanResult, make_planner
from planning.robot import load_robot
from planning.scene import AnalyticScene, load_builtin_scene
from service import recording
from service.recording import (
    OperationRecorder,
    RecordingStatus,
    check_recording,
    ellipsoid_mesh,
    icosphere,
    open_viewer,
    parse_count,
    parse_stats,
    rerun_cli,
)

CYCLE_PERIOD_S = 0.002  # 500 Hz streaming loop


@pytest.fixture(scope="module")
def bladder_plan() -> tuple[AnalyticScene, SaroaKinematics, object, PlanResult]:
    scene = load_builtin_scene("bladder")
    kin = SaroaKinematics(load_robot(), scene.setup)
    planner = make_planner("joint", kin, scene)
    planner.build()
    plan = planner.plan(np.array(scene.spec.default_start_mm), np.array(scene.spec.default_goal_mm))
    assert plan.ok, plan.reason
    return scene, kin, planner, plan


def _record_operation(
    rec: OperationRecorder, scene: AnalyticScene, kin: SaroaKinematics, planner, plan
) -> int:
    """Everything an operation logs; returns the number of cycles."""
    rec.log_scene(scene, map_boundary(scene, kin, 2000))
    rm = planner.roadmap
    rec.log_roadmap(rm.nodes, rm.edges, space="joint")
    rec.log_roadmap(plan.tip_mm, np.stack([np.arange(10), np.arange(1, 11)], 1), space="position")
    rec.log_plan(plan)
    # a stand-in timing: uniform in time over 2 s (the real one is planning.timing)
    m = plan.q_rad.shape[0]
    t = np.linspace(0.0, 2.0, m)
    qd = np.gradient(plan.q_rad, t, axis=0)
    qdd = np.gradient(qd, t, axis=0)
    rec.log_trajectory(t, plan.q_rad, qd, qdd)
    rec.log_operating_state(0.0, "moving", "operation op-1 started")
    n_cycles = 1000
    t_cyc = np.arange(n_cycles) * CYCLE_PERIOD_S
    idx = np.minimum((t_cyc / 2.0 * (m - 1)).astype(int), m - 1)
    rng = np.random.default_rng(0)
    setpoints = plan.q_rad[idx]
    measured = setpoints + rng.normal(0.0, 1e-4, setpoints.shape)
    pivot = np.abs(rng.normal(0.0, 0.05, n_cycles))
    clearance = rng.uniform(5.0, 40.0, n_cycles)
    cost_s = np.zeros(n_cycles)
    for k in range(n_cycles):
        t0 = time.perf_counter()
        rec.log_cycle(float(t_cyc[k]), setpoints[k], measured[k], pivot[k], clearance[k])
        cost_s[k] = time.perf_counter() - t0
    us = cost_s * 1e6
    print(  # a measurement, not an assertion (tests never assert wall-clock time)
        f"\nlog_cycle over {n_cycles} calls: mean {us.mean():.1f} us (flushes included), "
        f"median {np.median(us):.1f} us, p99 {np.percentile(us, 99):.1f} us, "
        f"max {us.max():.0f} us"
    )
    rec.log_safety_event(1.0, "clearance 4.8 mm below 5.0 mm", level="warning")
    rec.log_operating_state(float(t_cyc[-1]), "holding", "goal reached")
    return n_cycles


def test_full_bladder_recording_is_valid_and_lists_the_entities(
    tmp_path: Path, bladder_plan
) -> None:
    scene, kin, planner, plan = bladder_plan
    with OperationRecorder(tmp_path, "op-1", strict=True) as rec:
        assert rec.enabled and rec.path is not None
        assert rec.path.parent == tmp_path and rec.path.name.endswith("-op-1.rrd")
        n_cycles = _record_operation(rec, scene, kin, planner, plan)
    assert not rec.enabled and rec.errors == []
    assert rec.n_cycles == n_cycles
    assert rec.t_range_s == (0.0, 2.0)  # the trajectory spans 2 s, the cycles 1.998 s
    rec.close()  # idempotent

    summary = check_recording(rec.path)
    assert summary.ok, summary.reason
    assert summary.status is RecordingStatus.OK and summary.size_bytes > 10_000
    expected = {
        "patient/scene/cavity",
        "patient/scene/bladder",
        "patient/scene/port",
        "patient/roadmap",
        "patient/plan/tip_path",
        "patient/plan/wrist_path",
        "joint_space/boundary",
        "joint_space/boundary/points",
        "joint_space/roadmap",
        "joint_space/plan/path",
        "joint_space/plan/nodes",
        "plan/status",
        "trajectory/q_rad",
        "trajectory/qd_rad_s",
        "trajectory/qdd_rad_s2",
        "cycle/setpoint_q_rad",
        "cycle/measured_q_rad",
        "cycle/tracking_error_rad",
        "cycle/pivot_error_mm",
        "cycle/clearance_mm",
        "events/safety",
        "events/operating_state",
    }
    assert expected <= set(summary.entity_paths), expected - set(summary.entity_paths)
    assert "op_time" in summary.timelines
    assert {"Mesh3D:vertex_positions", "Scalars:scalars", "TextLog:text"} <= set(summary.components)
    # 1000 cycles + the trajectory's rows + static rows; 5 cycle entities x 1000 rows
    assert summary.n_rows >= 5 * n_cycles + 3 * plan.q_rad.shape[0]


def test_a_recording_that_was_not_closed_has_no_footer(tmp_path: Path) -> None:
    rec = OperationRecorder(tmp_path, "killed", strict=True)
    rec.log_safety_event(0.5, "estop", level="ERROR")
    rec.flush()
    assert rec.path is not None
    data = rec.path.read_bytes()
    rec.close()
    # what a SIGKILL leaves: the bytes flushed so far, no footer
    torn = tmp_path / "torn.rrd"
    torn.write_bytes(data)
    summary = check_recording(torn)
    assert summary.status is RecordingStatus.NO_FOOTER, summary.reason
    assert summary.readable and not summary.ok


def test_check_recording_on_missing_and_garbage_files(tmp_path: Path) -> None:
    assert check_recording(tmp_path / "nope.rrd").status is RecordingStatus.MISSING
    junk = tmp_path / "junk.rrd"
    junk.write_bytes(b"not a recording\n")
    summary = check_recording(junk)
    assert summary.status is RecordingStatus.UNREADABLE and not summary.readable
    assert "junk.rrd" in summary.reason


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

    monkeypatch.setattr(recording, "datetime", FrozenClock)
    stem = "20261213T093000.123456Z-op-9"
    (tmp_path / f"{stem}.rrd").write_bytes(b"precious")
    a = OperationRecorder(tmp_path, "op-9", strict=True)
    b = OperationRecorder(tmp_path, "op-9", strict=True)
    a.close()
    b.close()
    assert a.path == tmp_path / f"{stem}-1.rrd" and b.path == tmp_path / f"{stem}-2.rrd"
    assert (tmp_path / f"{stem}.rrd").read_bytes() == b"precious"
    assert check_recording(b.path).ok


def test_open_viewer_spawns_the_rerun_cli_on_the_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls: list[list[str]] = []
    monkeypatch.setattr(
        recording.subprocess, "Popen", lambda args, **kw: calls.append(list(args)) or "proc"
    )
    f = tmp_path / "x.rrd"
    with pytest.raises(FileNotFoundError, match="no such file"):
        open_viewer(f)
    f.write_bytes(b"")
    assert open_viewer(f) == "proc"
    assert calls == [[*rerun_cli(), str(f)]]
    assert Path(rerun_cli()[0]).parent == Path(sys.executable).parent


def test_unwritable_out_dir_does_not_raise_and_reports(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    with caplog.at_level(logging.WARNING, logger="service.recording"):
        rec = OperationRecorder(blocker / "recordings", "op-1")
        rec.log_cycle(0.0, np.zeros(5), np.zeros(5), 0.0, 10.0)
        rec.log_safety_event(0.0, "still fine")
        rec.flush()
        rec.close()
    assert not rec.enabled and rec.path is None
    assert len(rec.errors) == 1 and rec.errors[0].startswith("open: ")
    assert rec.error_counts == {"open": 1}
    assert sum("rerun recording" in m for m in caplog.messages) == 1
    with pytest.raises(OSError):
        OperationRecorder(blocker / "recordings", "op-1", strict=True)


def test_bad_input_is_counted_logged_once_and_raised_only_when_strict(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.WARNING, logger="service.recording"):
        rec = OperationRecorder(tmp_path, "lenient", cycle_flush_every=4)
        for k in range(3):
            rec.log_cycle(k * 0.002, np.zeros(4), np.zeros(5), 0.0, 10.0)  # 4 joints: bad
        rec.log_trajectory(np.zeros(3), np.zeros((3, 5)), np.zeros((2, 5)), np.zeros((3, 5)))
        for k in range(6):
            rec.log_cycle(k * 0.002, np.zeros(5), np.zeros(5), 0.0, 10.0)
        rec.close()
    assert rec.error_counts == {"log_cycle": 3, "log_trajectory": 1}
    assert "qd_rad_s shape (2, 5): expected (3, 5)" in rec.errors[-1]
    assert sum("rerun recording" in m for m in caplog.messages) == 2  # once per kind
    assert rec.n_cycles == 6  # the good cycles were all recorded
    assert check_recording(rec.path).ok

    strict = OperationRecorder(tmp_path, "strict", strict=True)
    with pytest.raises(ValueError, match="could not broadcast"):
        strict.log_cycle(0.0, np.zeros(4), np.zeros(5), 0.0, 10.0)
    with pytest.raises(ValueError, match="roadmap space 'cartesian'"):
        strict.log_roadmap(np.zeros((2, 3)), [[0, 1]], space="cartesian")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="edge index outside"):
        strict.log_roadmap(np.zeros((2, 3)), [[0, 2]])
    strict.close()


def test_a_recorder_never_closed_warns(tmp_path: Path) -> None:
    rec = OperationRecorder(tmp_path, "forgotten", strict=True)
    with pytest.warns(ResourceWarning, match="never closed"):
        rec.__del__()
    rec.close()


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


def test_ellipsoid_mesh_lies_on_the_ellipsoid() -> None:
    c, r = np.array([750.0, 0.0, -450.0]), np.array([75.0, 60.0, 40.0])
    v, _, n = ellipsoid_mesh(c, r, 2)
    assert np.allclose(np.sum(((v - c) / r) ** 2, axis=1), 1.0)
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
    assert np.all(np.einsum("ij,ij->i", n, v - c) > 0)
    assert v[:, 2].min() == pytest.approx(-490.0) and v[:, 0].max() == pytest.approx(825.0)


def test_parse_stats_reads_the_rerun_041_layout() -> None:
    text = (
        "Overview\n----------\nnum_chunks = 5\nnum_rows = 5\u2009930\n"
        "num_chunks_without_components = 0 (0.000%)\n\n"
        "Num chunks per entity\n---------------------\n/__properties: 1\n/cycle/e: 2\n\n"
        "Num chunks per index\n--------------------\nop_time: 3\n"
    )
    sec = parse_stats(text)
    assert sec["Overview"] == {
        "num_chunks": "5",
        "num_rows": "5\u2009930",
        "num_chunks_without_components": "0 (0.000%)",
    }
    assert parse_count(sec["Overview"]["num_rows"]) == 5930
    assert parse_count(sec["Overview"]["num_chunks_without_components"]) == 0
    assert sec["Num chunks per entity"] == {"/__properties": "1", "/cycle/e": "2"}
    assert sec["Num chunks per index"] == {"op_time": "3"}
