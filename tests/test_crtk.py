"""CRTK motions end to end over zenoh (issue 12 section 1): move_cp/cr/jp/jr, insert, home,
hold, servo_cr with its deadman, the Cartesian publications, and ``saroa client jog`` driven
through a pseudo-terminal."""

from __future__ import annotations

import contextlib
import json
import os
import pty
import select
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from service import api, crtk
from service.client import SaroaClient, ServiceError
from service.server import SaroaService
from tests.test_service_e2e import (
    HOME,
    NEAR,
    _start_service,
    enabled_and_idle,
    expect,
    wait_for,
)

TIP_TOLERANCE_MM = 0.5
PIVOT_TOLERANCE_MM = 0.1


@pytest.fixture(scope="module")
def crtk_service(
    tmp_path_factory: pytest.TempPathFactory,
) -> Iterator[tuple[SaroaService, SaroaClient, str]]:
    svc, endpoint = _start_service(tmp_path_factory.mktemp("crtk"))
    c = SaroaClient(endpoint, timeout_s=60.0)
    yield svc, c, endpoint
    c.close()
    svc.stop("tests done")


@pytest.fixture()
def armed(
    crtk_service: tuple[SaroaService, SaroaClient, str],
) -> tuple[SaroaService, SaroaClient, str]:
    """The module's service, ENABLED and idle before each test: a test that failed mid-move
    or left the arm quick-stopped does not fail the ones after it."""
    _svc, c, _ = crtk_service
    enabled_and_idle(c)
    return crtk_service


def _settled_state(c: SaroaClient) -> api.StateSnapshot:
    """The state once the arm is at rest (the tip stops changing)."""
    last: api.StateSnapshot | None = None
    for _ in range(100):
        s = c.state()
        if (
            last is not None
            and s.tip_mm is not None
            and last.tip_mm is not None
            and float(np.max(np.abs(np.subtract(s.tip_mm, last.tip_mm)))) < 0.005
        ):
            return s
        last = s
        time.sleep(0.05)
    assert last is not None
    return last


def _tip(c: SaroaClient) -> np.ndarray:
    s = _settled_state(c)
    assert s.tip_mm is not None and s.pivot_error_mm is not None
    return np.asarray(s.tip_mm, dtype=np.float64)


def _check_at(c: SaroaClient, tip_mm: np.ndarray) -> None:
    s = _settled_state(c)
    assert s.tip_mm is not None and s.pivot_error_mm is not None
    err = float(np.linalg.norm(np.asarray(s.tip_mm) - tip_mm))
    assert err < TIP_TOLERANCE_MM, (s.tip_mm, tip_mm.tolist(), err)
    assert s.pivot_error_mm < PIVOT_TOLERANCE_MM, s.pivot_error_mm


def test_move_cp_then_move_cr_reach_the_tip_goal(armed) -> None:  # type: ignore[no-untyped-def]
    _svc, c, _ = armed
    goal = np.asarray(NEAR[0])
    resp, final = c.motion_and_wait("move_cp", crtk.MoveCpRequest(tip_mm=tuple(goal)))
    assert resp.accepted, resp.reason
    expect(final, "succeeded")
    _check_at(c, goal)
    resp, final = c.motion_and_wait("move_cr", crtk.MoveCrRequest(delta_mm=(5.0, -5.0, -5.0)))
    assert resp.accepted, resp.reason
    expect(final, "succeeded")
    _check_at(c, goal + np.array([5.0, -5.0, -5.0]))


def test_move_jp_with_three_joints_and_move_jr(armed) -> None:  # type: ignore[no-untyped-def]
    svc, c, _ = armed
    kin = svc._context("bladder").kin
    q_goal = kin.ik_one(np.asarray(HOME))
    resp, final = c.motion_and_wait(
        "move_jp", crtk.MoveJpRequest(joints_rad=[float(v) for v in q_goal[:3]])
    )
    assert resp.accepted, resp.reason
    expect(final, "succeeded")
    _check_at(c, np.asarray(HOME))
    resp, final = c.motion_and_wait("move_jr", crtk.MoveJrRequest(delta_rad=(0.01, 0.0, -0.01)))
    assert resp.accepted, resp.reason
    expect(final, "succeeded")
    q2 = q_goal[:3] + np.array([0.01, 0.0, -0.01])
    _check_at(c, kin.tip_mm(q2[None, :])[0])
    with pytest.raises(ServiceError) as exc:  # five joints off the pivot constraint
        c.motion("move_jp", crtk.MoveJpRequest(joints_rad=[*map(float, q_goal[:4]), 0.0]))
    assert exc.value.error == "invalid_request" and "pivot constraint" in exc.value.message


def test_insert_moves_the_tip_along_the_shaft(armed) -> None:  # type: ignore[no-untyped-def]
    svc, c, _ = armed
    port = np.asarray(svc._context("bladder").kin.port_mm)
    t0 = _tip(c)
    axis = (t0 - port) / np.linalg.norm(t0 - port)
    resp, final = c.motion_and_wait("insert", crtk.InsertRequest(depth_mm=8.0))
    assert resp.accepted, resp.reason
    expect(final, "succeeded")
    _check_at(c, t0 + 8.0 * axis)
    resp, final = c.motion_and_wait("insert", crtk.InsertRequest(depth_mm=-8.0))
    assert resp.accepted, resp.reason
    expect(final, "succeeded")
    _check_at(c, t0)
    resp = c.motion("insert", crtk.InsertRequest(depth_mm=190.0))  # into the bladder
    assert not resp.accepted and "insert at most" in resp.reason, resp.reason


def test_home_goes_to_the_scenes_start_pose_and_hold_stops_a_move(armed) -> None:  # type: ignore[no-untyped-def]
    _svc, c, _ = armed
    resp = c.motion("move_cp", crtk.MoveCpRequest(tip_mm=(700.0, 87.0, -400.0)))
    assert resp.accepted, resp.reason
    wait_for(lambda: c.state().operating_state == "BUSY")
    time.sleep(1.0)
    r = c.hold()
    assert r.ok, r.reason
    wait_for(lambda: c.state().operating_state == "ENABLED", 15.0)
    resp, final = c.motion_and_wait("home", crtk.HomeRequest(pose="start"))
    assert resp.accepted, resp.reason
    expect(final, "succeeded")
    _check_at(c, np.asarray(HOME))


def test_servo_cr_follows_the_increments_and_the_deadman_stops_it(armed) -> None:  # type: ignore[no-untyped-def]
    """A 50 Hz stream of 0.2 mm increments (10 mm/s) for one second moves the tip about
    10 mm along +y, on the pivot; when the stream stops, the deadman (100 ms) brings the arm
    to a controlled stop and the servo operation ends succeeded."""
    svc, c, _ = armed
    t0 = _tip(c)
    finals: list[api.OperationUpdate] = []
    sub = c.session.declare_subscriber(
        f"{svc.prefix}/operation/*",
        lambda s: finals.append(api.OperationUpdate.model_validate_json(s.payload.to_bytes())),
    )
    try:
        t_next = time.monotonic()
        for _ in range(50):
            try:
                assert c.servo_cr((0.0, 0.2, 0.0)).ok
            except ServiceError as exc:  # while the servo operation starts: one or two
                assert exc.error == "busy", exc
            t_next += 0.02
            time.sleep(max(t_next - time.monotonic(), 0.0))
        assert c.state().operating_state == "BUSY"
        wait_for(lambda: any(u.phase == "final" for u in finals), 5.0)
    finally:
        sub.undeclare()  # type: ignore[no-untyped-call]
    final = next(u for u in finals if u.phase == "final")
    expect(final, "succeeded")
    assert "deadman" in final.reason or "no command" in final.reason, final.reason
    t1 = _tip(c)
    moved = t1 - t0
    assert 8.0 < moved[1] < 10.5 and abs(moved[0]) < 0.5 and abs(moved[2]) < 0.5, moved
    s = c.state()
    assert s.pivot_error_mm is not None and s.pivot_error_mm < PIVOT_TOLERANCE_MM
    assert s.operating_state == "ENABLED"


def test_a_servo_increment_into_an_organ_is_refused_and_changes_nothing(armed) -> None:  # type: ignore[no-untyped-def]
    _svc, c, _ = armed
    with pytest.raises(ServiceError) as exc:
        c.call_raw("servo_cr", json.dumps({"delta_mm": [0.0, 0.0, 5.0]}).encode())
    assert exc.value.error == "invalid_request" and "2.0 mm" in exc.value.message
    assert c.state().operating_state == "ENABLED"


def test_measured_cp_is_published_on_the_pivot(armed) -> None:  # type: ignore[no-untyped-def]
    svc, c, _ = armed
    got: list[api.CartesianMsg] = []
    sub = c.session.declare_subscriber(
        f"{svc.prefix}/measured_cp",
        lambda s: got.append(api.CartesianMsg.model_validate_json(s.payload.to_bytes())),
    )
    try:
        wait_for(lambda: len(got) >= 3, 5.0)
    finally:
        sub.undeclare()  # type: ignore[no-untyped-call]
    m = got[-1]
    assert abs(float(np.linalg.norm(m.direction)) - 1.0) < 1e-9
    assert m.pivot_error_mm < PIVOT_TOLERANCE_MM
    s = c.state()
    assert s.nearest_surface in ("bladder", "cavity") and s.nearest_surface_mm is not None


def _read_until(fd: int, pattern: bytes, timeout_s: float) -> bytes:
    out = b""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end and pattern not in out:
        r, _, _ = select.select([fd], [], [], 0.1)
        if r:
            try:
                out += os.read(fd, 4096)
            except OSError:
                break
    return out


def test_saroa_client_jog_in_a_pseudo_terminal(armed, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """The keyboard jog: holding the right arrow (auto-repeat every 30 ms for 0.6 s) moves
    the tip +y at the default 2 mm/s; releasing it lets the deadman stop the arm; q quits."""
    _svc, c, endpoint = armed
    t0 = _tip(c)
    pid, fd = pty.fork()
    if pid == 0:  # the child: saroa client jog on the pty
        os.execv(
            sys.executable,
            [sys.executable, "-m", "service.cli", "client", "jog", "--connect", endpoint],
        )
    try:
        banner = _read_until(fd, b"q quit", 60.0)
        assert b"jog:" in banner, banner
        t_end = time.monotonic() + 0.6
        while time.monotonic() < t_end:
            os.write(fd, b"\x1b[C")  # right arrow: +y
            time.sleep(0.03)
        time.sleep(0.6)  # released: the deadman stops it
        os.write(fd, b"q")
        tail = _read_until(fd, b"jog: quit", 10.0)
        assert b"jog: quit" in tail, tail[-300:]
        _, status = os.waitpid(pid, 0)
        assert os.WEXITSTATUS(status) == 0
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, 9)
        os.close(fd)
    moved = _tip(c) - t0
    assert 0.5 < moved[1] < 3.0 and abs(moved[0]) < 0.3, moved
    assert c.state().operating_state == "ENABLED"
