"""The telemetry ring: wraparound, overflow counts, torn reads (hypothesis), two processes."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.control.ring import SLOT_DTYPE, TelemetryRing


def _write(ring: TelemetryRing, k: int) -> bool:
    """Slot number k, its payload a function of k (so a mixed-up slot shows)."""
    q = np.full(5, float(k))
    return ring.write(
        t_s=k * 0.004,
        cycle=k,
        sync_index=10 * k,
        kind=k % 5,
        setpoint_rad=None if k % 7 == 0 else q,
        measured_rad=q + 0.5,
        measured_qd_rad_s=-q,
        pivot_error_mm=k / 1000.0,
        clearance_mm=np.inf if k % 3 else float(k),
        lateness_s=1e-6 * k,
        severity=k % 4,
        segment_id=f"seg-{k % 11}".encode(),
    )


def _check_rows(batch: object, ks: list[int]) -> None:
    from service.control.interface import TelemetryBatch

    assert isinstance(batch, TelemetryBatch)
    assert list(batch.cycle) == ks
    for row, k in enumerate(ks):
        assert batch.t_s[row] == k * 0.004
        assert batch.sync_index[row] == 10 * k
        assert batch.kind[row] == k % 5
        if k % 7 == 0:
            assert np.all(np.isnan(batch.setpoint_rad[row]))
        else:
            assert np.all(batch.setpoint_rad[row] == k)
        assert np.all(batch.measured_rad[row] == k + 0.5)
        assert np.all(batch.measured_qd_rad_s[row] == -k)
        assert batch.segment_id[row] == f"seg-{k % 11}"
        assert batch.severity[row] == k % 4


def test_round_trip_and_consumer_attach(tmp_path: Path) -> None:
    prod = TelemetryRing.create(8, tmp_path)
    cons = TelemetryRing.attach(prod.path)
    for k in range(5):
        assert _write(prod, k)
    b = cons.drain()
    _check_rows(b, [0, 1, 2, 3, 4])
    assert (b.dropped, b.torn) == (0, 0)
    assert len(cons.drain()) == 0
    cons.close()
    prod.close()
    assert not prod.path.exists()


def test_full_ring_drops_newest_and_counts(tmp_path: Path) -> None:
    prod = TelemetryRing.create(4, tmp_path)
    cons = TelemetryRing.attach(prod.path)
    results = [_write(prod, k) for k in range(10)]
    assert results == [True] * 4 + [False] * 6
    assert prod.dropped == 6
    b = cons.drain()
    _check_rows(b, [0, 1, 2, 3])
    assert b.dropped == 6
    assert _write(prod, 10)  # room again after the drain
    b2 = cons.drain()
    _check_rows(b2, [10])
    assert b2.dropped == 0  # counted once, in the drain that saw it
    prod.close()
    cons.close()


def test_not_a_ring_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "junk"
    p.write_bytes(b"x" * 4096)
    with pytest.raises(ValueError, match="not a version-1 telemetry ring"):
        TelemetryRing.attach(p)


def test_torn_slot_is_skipped_and_counted(tmp_path: Path) -> None:
    """A slot whose sequence number says 'being written' (odd) or 'another lap' is never
    returned as data."""
    prod = TelemetryRing.create(8, tmp_path)
    cons = TelemetryRing.attach(prod.path)
    for k in range(6):
        _write(prod, k)
    view = np.ndarray((8,), dtype=SLOT_DTYPE, buffer=prod._mm, offset=128)
    view["seq"][2] = 2 * 2 + 1  # slot 2 in the middle of a write
    view["seq"][4] = 2 * (4 + 8) + 2  # slot 4 from a later lap
    b = cons.drain()
    _check_rows(b, [0, 1, 3, 5])
    assert b.torn == 2
    prod.close()
    cons.close()


@settings(max_examples=60, deadline=None)
@given(
    capacity=st.integers(1, 9),
    ops=st.lists(
        st.one_of(
            st.tuples(st.just("write"), st.integers(1, 20)),
            st.tuples(st.just("drain"), st.integers(1, 12) | st.none()),
            st.tuples(st.just("tear"), st.integers(0, 50)),
        ),
        max_size=40,
    ),
)
def test_property_wraparound_drops_and_tears(
    tmp_path_factory: pytest.TempPathFactory, capacity: int, ops: list[tuple[str, int | None]]
) -> None:
    """Over any interleaving of writes, drains and simulated tears: every row returned is the
    slot written with that number, in order; each attempted write is returned, dropped or
    torn exactly once; the producer never blocks (a write returns at once, True or False)."""
    d = tmp_path_factory.mktemp("ring")
    prod = TelemetryRing.create(capacity, d)
    cons = TelemetryRing.attach(prod.path)
    view = np.ndarray((capacity,), dtype=SLOT_DTYPE, buffer=prod._mm, offset=128)
    attempted = 0
    accepted: list[int] = []
    consumed = 0  # accepted slots drained so far (returned or torn)
    got: list[int] = []
    dropped = torn = 0
    torn_ks: set[int] = set()

    def drain(limit: int | None) -> None:
        nonlocal consumed, dropped, torn
        b = cons.drain(limit)
        _check_rows(b, [int(c) for c in b.cycle])
        got.extend(int(c) for c in b.cycle)
        dropped += b.dropped
        torn += b.torn
        consumed += len(b) + b.torn

    for op, arg in ops:
        if op == "write":
            assert arg is not None
            for _ in range(arg):
                if _write(prod, attempted):
                    accepted.append(attempted)
                attempted += 1
        elif op == "tear":
            unread = [k for k in accepted[consumed:] if k not in torn_ks]
            if unread and arg is not None:
                k = unread[arg % len(unread)]
                w = accepted.index(k)  # the slot's write count (dropped writes take none)
                view["seq"][w % capacity] = 2 * w + 1  # as if its write were in progress
                torn_ks.add(k)
        else:
            drain(arg)
    drain(None)
    assert got == sorted(got)
    assert set(got) | torn_ks == set(accepted)
    assert not set(got) & torn_ks
    assert torn == len(torn_ks)
    assert dropped == attempted - len(accepted) == prod.dropped
    prod.close()
    cons.close()


PRODUCER = textwrap.dedent(
    """
    import sys
    import numpy as np
    from service.control.ring import TelemetryRing
    ring = TelemetryRing.create(256)
    print(ring.path, flush=True)
    sys.stdin.readline()
    n = int(sys.argv[1])
    q = np.zeros(5)
    for k in range(n):
        q[:] = k
        ring.write(t_s=float(k), cycle=k, sync_index=k, kind=1, setpoint_rad=q,
                   measured_rad=q, measured_qd_rad_s=q, pivot_error_mm=float(k),
                   clearance_mm=float(k), lateness_s=0.0, severity=0, segment_id=b"s")
    print(ring.dropped, flush=True)
    sys.stdin.readline()
    ring.close()
    """
)


def test_two_processes_never_tear(tmp_path: Path) -> None:
    """A producer process writing flat out against this process draining: every slot read is
    whole (payload == its number), none torn, read + dropped == written."""
    n = 60_000
    p = subprocess.Popen(
        [sys.executable, "-c", PRODUCER, str(n)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert p.stdin is not None and p.stdout is not None
    try:
        path = p.stdout.readline().strip()
        cons = TelemetryRing.attach(path)
        p.stdin.write("go\n")
        p.stdin.flush()
        got: list[int] = []
        torn = dropped = 0
        while p.poll() is None and len(got) + dropped < n:
            b = cons.drain()
            for row in range(len(b)):
                k = int(b.cycle[row])
                assert np.all(b.setpoint_rad[row] == k) and b.pivot_error_mm[row] == k
                got.append(k)
            torn += b.torn
            dropped += b.dropped
        produced_dropped = int(p.stdout.readline())
        b = cons.drain()
        got.extend(int(c) for c in b.cycle)
        dropped += b.dropped
        torn += b.torn
        assert torn == 0
        assert got == sorted(got) and len(set(got)) == len(got)
        assert len(got) + produced_dropped == n
        assert dropped == produced_dropped
        p.stdin.write("done\n")
        p.stdin.flush()
        cons.close()
    finally:
        p.wait(10)
