"""Issue 9's findings against the whole service over zenoh: each reproduces what an outside
tester (or an attacker on the same network) did, and failed on the code before the lifecycle
and the control process.

The service, its control process and the simulated arm run as in ``tests/test_service_e2e.py``.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import shutil
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from service import api
from service.client import SaroaClient, ServiceError
from service.journal import read_journal
from service.server import SaroaService
from service.settings import load_settings
from tests.test_service_e2e import (
    FAR,
    NEAR,
    _follow,
    _progressed,
    _start_service,
    away_from_far,
    enabled_and_idle,
    expect,
    free_port,
    goal,
    reset_or_recover,
    sim,
    wait_for,
    wait_state,
)


@pytest.fixture(scope="module")
def cmd_service(
    tmp_path_factory: pytest.TempPathFactory,
) -> Iterator[tuple[SaroaService, SaroaClient]]:
    svc, endpoint = _start_service(tmp_path_factory.mktemp("cmd"))
    c = SaroaClient(endpoint, timeout_s=60.0)
    yield svc, c
    c.close()
    svc.stop("tests done")


@pytest.fixture()
def armed(cmd_service: tuple[SaroaService, SaroaClient]) -> tuple[SaroaService, SaroaClient]:
    """The module's service, ENABLED and idle before each test (an estopped or failed test
    before it does not fail this one)."""
    _svc, c = cmd_service
    enabled_and_idle(c)
    away_from_far(c)
    return cmd_service


def _q(svc: SaroaService) -> np.ndarray:
    assert svc.control is not None
    return np.asarray(svc.control.status().measured_q_rad, dtype=np.float64)


ESTOP_BODIES = [
    b"STOP",
    b'{"emergency": true}',
    b"\xff",
    b"{" + b" " * 70_000 + b"}",
    b"",
]


def test_finding_1_an_estop_is_never_refused_whatever_its_body(armed) -> None:  # type: ignore[no-untyped-def]
    """During a move, estop bodies that were answered malformed_json / invalid_request /
    payload_too_large (and the arm moved on 0.26-0.28 rad in the next second) now quick-stop
    the arm first: the reply is ok and may say the body was ignored; the arm stops."""
    svc, c = armed
    for body in ESTOP_BODIES:
        updates, done = _follow(c, api.ExecuteRequest(plan=goal(FAR)))
        _progressed(c, updates, 0.1)
        raw = c.call_raw("estop", body)
        q0 = _q(svc)
        reply = api.CommandResponse.model_validate_json(raw)
        assert reply.ok, (body[:20], reply.reason)
        if body not in (b"",):
            assert "body ignored" in reply.reason, reply.reason
        assert done.wait(10)
        expect(updates[-1], "cancelled")
        time.sleep(1.0)
        moved = float(np.max(np.abs(_q(svc) - q0)))
        assert moved < 0.06, f"body {body[:20]!r}: moved {moved:.3f} rad after the estop"
        assert c.state().operating_state == "FAULT"
        reset_or_recover(c)


def test_finding_1_an_estop_put_stops_the_arm_too(armed) -> None:  # type: ignore[no-untyped-def]
    """``estop`` as a zenoh put (no reply possible), with a body that is not JSON."""
    svc, c = armed
    updates, done = _follow(c, api.ExecuteRequest(plan=goal(FAR)))
    _progressed(c, updates, 0.1)
    c.session.put(f"{svc.prefix}/estop", b"\xff\xfe not json")
    assert done.wait(10)
    expect(updates[-1], "cancelled")
    wait_state(c, "FAULT")
    reset_or_recover(c)


def test_finding_3_an_execute_never_starts_after_an_estop(armed) -> None:  # type: ignore[no-untyped-def]
    """An estop 10-48 ms after an execute let the operation start after the estop was
    journaled (FAULT -> BUSY) in 11 of 20 tries. Now the journal never has an
    ``operation_start`` after the ``estop`` of the same try, and the arm stays in FAULT."""
    svc, c = armed
    rng = random.Random(9)
    for attempt in range(12):
        replies: list[bytes | Exception] = []
        req = api.ExecuteRequest(plan=goal(NEAR[attempt % 3])).model_dump_json().encode()

        def send(req: bytes = req, replies: list[bytes | Exception] = replies) -> None:
            try:
                replies.append(c.call_raw("execute", req))
            except ServiceError as exc:
                replies.append(exc)

        seq0 = len(read_journal(svc.settings.journal_path).records)
        t = threading.Thread(target=send)
        t.start()
        time.sleep(rng.uniform(0.010, 0.048))
        assert api.CommandResponse.model_validate_json(c.call_raw("estop", b"{}")).ok
        t.join(30)
        wait_for(lambda: svc.life.op is None, 15.0)
        records = read_journal(svc.settings.journal_path).records[seq0:]
        types = [r["type"] for r in records]
        assert "estop" in types, types
        after = types[types.index("estop") :]
        assert "operation_start" not in after, f"try {attempt}: {types}"
        assert c.state().operating_state == "FAULT", attempt
        reset_or_recover(c)


def test_finding_4_operation_ids_are_honoured(armed) -> None:  # type: ignore[no-untyped-def]
    """``cancel {"operation_id": "000000000000"}`` cancelled the running operation; pause
    and resume with a wrong id paused/resumed it. Now: not_found, and nothing changes."""
    _svc, c = armed
    accepted: list[api.ExecuteResponse] = []
    updates, done = _follow(c, api.ExecuteRequest(plan=goal(FAR)), accepted)
    _progressed(c, updates, 0.05)
    wrong = json.dumps({"operation_id": "000000000000"}).encode()
    for name in ("cancel", "pause", "resume"):
        with pytest.raises(ServiceError) as exc:
            c.call_raw(name, wrong)
        assert exc.value.error == "not_found", (name, exc.value)
        assert c.state().operating_state == "BUSY", name
    op_id = accepted[0].operation_id if accepted else updates[0].operation_id
    r = api.CommandResponse.model_validate_json(
        c.call_raw("pause", json.dumps({"operation_id": op_id}).encode())
    )
    assert r.ok, r.reason
    wait_state(c, "PAUSED")
    r = api.CommandResponse.model_validate_json(
        c.call_raw("cancel", json.dumps({"operation_id": op_id}).encode())
    )
    assert r.ok, r.reason
    assert done.wait(10)
    expect(updates[-1], "cancelled")


def test_finding_9_every_queryable_answers_errors_the_same_way(armed) -> None:  # type: ignore[no-untyped-def]
    """``state``, ``cancel`` and ``pause`` sent errors as OK replies; now every error is an
    error reply the client raises, and a 20000-deep JSON is malformed_json, not internal."""
    _svc, c = armed
    for name in ("state", "cancel", "pause", "resume", "enable", "disable", "reset", "recover"):
        with pytest.raises(ServiceError) as exc:
            c.call_raw(name, b"{not json")
        assert exc.value.error == "malformed_json", (name, exc.value)
    deep = b"[" * 20_000 + b"]" * 20_000
    for name in ("plan", "execute", "state"):
        with pytest.raises(ServiceError) as exc:
            c.call_raw(name, deep)
        assert exc.value.error == "malformed_json", (name, exc.value)
    for body in (
        b'{"goal": {"tip_mm": ["700", "87", "-400"]}}',
        b'{"goal": {"tip_mm": [700, 87, -400]}, "velocity_scaling": "1"}',
    ):
        with pytest.raises(ServiceError) as exc:
            c.call_raw("plan", body)
        assert exc.value.error == "invalid_request", (body, exc.value)
    with pytest.raises(ServiceError) as exc:
        c.call_raw(
            "execute", b'{"plan": {"goal": {"tip_mm": [700, 87, -400]}, "plan_only": "yes"}}'
        )
    assert exc.value.error == "invalid_request"
    assert c.state().operating_state == "ENABLED"


def test_finding_10_a_drive_that_will_not_enable_is_named(tmp_path: Path) -> None:
    """A drive that will not enable raised EnableTimeoutError, answered ``internal``; now the
    answer names the drive and the reason, and the arm stays DISABLED."""
    svc, endpoint = _start_service(tmp_path)
    try:
        with SaroaClient(endpoint, timeout_s=60.0) as c:
            sim(svc).safe_torque_off(3)
            r = c.command("enable")
            assert not r.ok and "node 3" in r.reason, r.reason
            snap = c.state()
            assert snap.operating_state == "DISABLED", snap
            sim(svc).safe_torque_off(3, False)
            assert c.command("enable").ok
    finally:
        svc.stop("test done")


@contextlib.contextmanager
def _tiny_fs(where: Path, size: str) -> Iterator[Path]:
    """A tmpfs of ``size`` mounted at ``where`` (root only: this machine's tests run as root)."""
    where.mkdir(parents=True, exist_ok=True)
    subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)], check=True)
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)


def _fill(d: Path) -> Path:
    """Fill a file system with one file until ENOSPC; returns the file (remove it to free)."""
    f = d / "filler"
    # unbuffered, and the suppress outside the file: closing a buffered file on a full disk
    # raises ENOSPC once more
    with contextlib.suppress(OSError), f.open("wb", buffering=0) as fh:
        while True:
            fh.write(b"\0" * 4096)
            fh.flush()
    return f


needs_root = pytest.mark.skipif(
    os.geteuid() != 0 or shutil.which("mount") is None, reason="mounting a tmpfs needs root"
)


@needs_root
def test_finding_7_a_full_journal_disk_faults_the_service_and_refuses_moves(tmp_path: Path) -> None:
    """With the journal's disk full, an ``operation_result`` write failed and left a torn line
    in the middle of the journal; the state stayed ENABLED and moves were accepted. Now the
    service goes to FAULT ("journal unavailable"), refuses new operations, leaves no torn
    line, and a reset works again once the disk has room."""
    with _tiny_fs(tmp_path / "jfs", "256k") as jdir:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        s = load_settings(
            listen=endpoint,
            data_dir=tmp_path,
            recordings_dir=tmp_path / "rec",
            journal_path=jdir / "j.jsonl",
        )
        svc = SaroaService(s)
        svc.start()
        try:
            with SaroaClient(endpoint, timeout_s=60.0) as c:
                assert c.command("enable").ok
                reset_or_recover(c)
                filler = _fill(jdir)
                _updates, done = _follow(c, api.ExecuteRequest(plan=goal(NEAR[0])))
                assert done.wait(30)
                wait_state(c, "FAULT", 10.0)
                assert "journal unavailable" in c.state().reason
                with pytest.raises(ServiceError) as exc:
                    c.execute(api.ExecuteRequest(plan=goal(NEAR[1])))
                assert exc.value.error == "faulted" and "journal" in exc.value.message
                filler.unlink()
                r = c.command("reset")
                assert r.ok, r.reason
                assert c.state().operating_state == "ENABLED"
            scan = read_journal(jdir / "j.jsonl")
            assert not scan.bad_lines, scan.bad_lines  # no torn line anywhere
        finally:
            svc.stop("test done")


@needs_root
def test_finding_7_a_full_recordings_disk_is_named_in_the_final(tmp_path: Path) -> None:
    """With the recordings' disk full, the final result named a truncated file, or
    ``recording: null``, with no reason. Now the final says the recording failed, and why."""
    with _tiny_fs(tmp_path / "rfs", "64k") as rdir:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        s = load_settings(
            listen=endpoint,
            data_dir=tmp_path,
            recordings_dir=rdir,
            journal_path=tmp_path / "j.jsonl",
        )
        svc = SaroaService(s)
        svc.start()
        try:
            with SaroaClient(endpoint, timeout_s=60.0) as c:
                assert c.command("enable").ok
                reset_or_recover(c)
                _fill(rdir)
                _resp, final = c.execute_and_wait(api.ExecuteRequest(plan=goal(NEAR[0])))
                expect(final, "succeeded")
                assert final is not None and final.metrics is not None
                err = final.metrics.get("recording_error")
                assert err, final.metrics
            records = read_journal(tmp_path / "j.jsonl").records
            res = [r for r in records if r["type"] == "operation_result"]
            assert res and res[-1]["recording"]["status"] == "failed", res[-1]
            assert res[-1]["recording"]["reason"], res[-1]
        finally:
            svc.stop("test done")


def test_a_cancel_before_the_first_setpoint_rejects_the_execute(armed) -> None:  # type: ignore[no-untyped-def]
    """A cancel that reaches the service while the execute is still being prepared: the
    execute is answered rejected (it never moved), and no final is owed."""
    _svc, c = armed
    out: list[api.ExecuteResponse] = []
    t = threading.Thread(target=lambda: out.append(c.execute(api.ExecuteRequest(plan=goal(FAR)))))
    t.start()
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        r = c.command("cancel")
        if r.ok:
            break
    t.join(30)
    assert out
    if out[0].accepted:  # it had started before the cancel: a controlled stop
        wait_state(c, "ENABLED", 20.0)
    else:
        assert "cancelled" in out[0].reason, out[0].reason
    assert c.state().operating_state == "ENABLED"


def test_execute_after_disable_is_refused_at_once(armed) -> None:  # type: ignore[no-untyped-def]
    _svc, c = armed
    assert c.command("disable").ok
    t0 = time.monotonic()
    with pytest.raises(ServiceError) as exc:
        c.execute(api.ExecuteRequest(plan=goal(NEAR[0])))
    assert exc.value.error == "faulted" and "enable" in exc.value.message
    assert time.monotonic() - t0 < 5.0
    assert c.command("enable").ok
    reset_or_recover(c)
