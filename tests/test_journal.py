"""The durable journal: round trip, sequence across reopen, torn tails, kill -9, NaN, threads."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service import journal as journal_mod
from service.journal import (
    FsyncPolicy,
    Journal,
    JournalError,
    JournalUnavailable,
    encode_record,
    interrupted_operations,
    operations,
    read_journal,
    recording_status,
    scan_bytes,
)

REPO = Path(__file__).resolve().parents[1]


class FaultyOS:
    """The ``os`` module as :mod:`service.journal` sees it, with failures injected on demand.

    ``write_fails``: one entry per coming ``write``: ``("half", errno)`` writes the first half
    and returns that short count, then the next ``write`` raises ``errno`` (what a file
    system that fills up mid-line does); ``("none", errno)`` raises at once.
    ``fsync_fails`` / ``truncate_fails``: errnos raised by the coming ``fsync`` of newly
    written data / ``ftruncate`` calls. Every other call, and every call once the lists are
    empty, is the real one.
    """

    def __init__(self) -> None:
        self.write_fails: list[tuple[str, int]] = []
        self.fsync_fails: list[int] = []
        self.truncate_fails: list[int] = []
        self._raise_next: int | None = None
        self._wrote = False

    def __getattr__(self, name: str) -> object:
        return getattr(os, name)

    def write(self, fd: int, data: bytes | memoryview) -> int:
        if self._raise_next is not None:
            code, self._raise_next = self._raise_next, None
            raise OSError(code, os.strerror(code))
        if self.write_fails:
            how, code = self.write_fails.pop(0)
            if how == "half" and len(data) > 1:
                self._raise_next = code
                self._wrote = True
                return os.write(fd, bytes(data[: len(data) // 2]))
            raise OSError(code, os.strerror(code))
        self._wrote = True
        return os.write(fd, data)

    def fsync(self, fd: int) -> None:
        wrote, self._wrote = self._wrote, False
        if self.fsync_fails and wrote:
            code = self.fsync_fails.pop(0)
            raise OSError(code, os.strerror(code))
        os.fsync(fd)

    def ftruncate(self, fd: int, size: int) -> None:
        if self.truncate_fails:
            code = self.truncate_fails.pop(0)
            raise OSError(code, os.strerror(code))
        self._wrote = False  # what was written is gone again
        os.ftruncate(fd, size)


class FakeClock:
    """A clock that advances by ``step_s`` on every reading."""

    def __init__(self, start_s: float, step_s: float) -> None:
        self.t_s = start_s
        self.step_s = step_s

    def __call__(self) -> float:
        self.t_s += self.step_s
        return self.t_s


def test_round_trip_with_injected_clocks(tmp_path: Path) -> None:
    path = tmp_path / "j.jsonl"
    wall, mono = FakeClock(1_765_584_000.0, 0.5), FakeClock(100.0, 0.25)
    with Journal(path, wall_clock_s=wall, mono_clock_s=mono) as j:
        assert j.scan.records == () and not j.scan.torn_tail
        r0 = j.append("startup", {"version": "0.1.0"})
        r1 = j.append(
            "request",
            {"goal_mm": np.array([705.0, -26.0, -330.0]), "k": np.int64(3), "op": "op-1"},
        )
        r2 = j.append("shutdown")
    assert r0 == {
        "seq": 0,
        "t_wall_s": 1_765_584_000.5,
        "t_mono_s": 100.25,
        "type": "startup",
        "version": "0.1.0",
    }
    assert r1["goal_mm"] == [705.0, -26.0, -330.0] and r1["k"] == 3
    assert r2["seq"] == 2 and r2["t_mono_s"] == 100.75
    lines = path.read_bytes().split(b"\n")
    assert lines[-1] == b"" and len(lines) == 4
    assert [json.loads(x) for x in lines[:3]] == [r0, r1, r2]
    # header keys come first, in a fixed order
    assert list(json.loads(lines[1]))[:4] == ["seq", "t_wall_s", "t_mono_s", "type"]
    scan = read_journal(path)
    assert scan.ok and scan.records == (r0, r1, r2) and scan.next_seq == 3


def test_sequence_continues_after_reopen(tmp_path: Path) -> None:
    path = tmp_path / "j.jsonl"
    with Journal(path, fsync="never") as j:
        for i in range(3):
            j.append("state_transition", {"to": f"s{i}"})
    with Journal(path, fsync="never") as j:
        assert j.next_seq == 3 and len(j.scan.records) == 3
        rec = j.append("operation_result", {"status": "success"})
    assert rec["seq"] == 3
    scan = read_journal(path)
    assert scan.ok and [r["seq"] for r in scan.records] == [0, 1, 2, 3]


def test_torn_tail_is_cut_off_on_open_and_kept_in_a_repair_record(tmp_path: Path) -> None:
    # a torn last line left in place would end up in the middle once the next record comes
    # (issue 9, finding 7); it is cut off, and its bytes are kept in a journal_repair record
    path = tmp_path / "j.jsonl"
    with Journal(path, fsync="never") as j:
        j.append("startup")
        j.append("request", {"op": "a"})
    whole = encode_record({"seq": 2, "t_wall_s": 1.0, "t_mono_s": 2.0, "type": "request"})
    good_size = path.stat().st_size
    with path.open("ab") as f:
        f.write(whole[:25])  # what a power cut mid-write could leave
    scan = read_journal(path)
    assert scan.torn_tail and len(scan.records) == 2 and scan.next_seq == 2
    assert len(scan.bad_lines) == 1 and scan.bad_lines[0].line_no == 3
    assert scan.bad_lines[0].reason.startswith("torn last line")
    assert scan.torn_tail_offset == good_size and not scan.torn_tail_is_record
    assert not scan.ok

    with Journal(path, fsync="never") as j:
        assert j.scan.torn_tail  # what was found, before the repair
        assert j.repair is not None and j.repair["seq"] == 2
        assert j.repair["offset"] == good_size and j.repair["removed_bytes"] == 25
        assert j.repair["removed_text"] == whole[:25].decode()
        assert j.append("safety_event", {"text": "after the tear"})["seq"] == 3
        j.append("shutdown")
    after = read_journal(path)
    assert after.ok  # no bad line anywhere
    assert [r["type"] for r in after.records] == [
        "startup",
        "request",
        "journal_repair",
        "safety_event",
        "shutdown",
    ]


def test_a_repair_that_cannot_be_written_leaves_the_file_as_it_was(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "j.jsonl"
    with Journal(path, fsync="never") as j:
        j.append("startup")
    with path.open("ab") as f:
        f.write(b'{"seq":1,"t_wa')
    before = path.read_bytes()
    fake = FaultyOS()
    fake.write_fails.append(("half", errno.ENOSPC))
    monkeypatch.setattr(journal_mod, "os", fake)
    with pytest.raises(JournalUnavailable, match="journal_repair record not written"):
        Journal(path, fsync="never")
    assert path.read_bytes() == before  # the torn bytes are back: opening lost nothing
    monkeypatch.setattr(journal_mod, "os", os)
    with Journal(path, fsync="never") as j:  # and the lock was released
        assert j.repair is not None
    assert read_journal(path).ok


def test_torn_tail_missing_only_its_newline_counts_as_a_record(tmp_path: Path) -> None:
    path = tmp_path / "j.jsonl"
    line = encode_record({"seq": 0, "t_wall_s": 1.0, "t_mono_s": 2.0, "type": "startup"})
    path.write_bytes(line[:-1])
    scan = read_journal(path)
    assert scan.torn_tail and len(scan.records) == 1 and not scan.bad_lines
    with Journal(path, fsync="never") as j:
        assert j.append("shutdown")["seq"] == 1  # no duplicate seq 0
    assert read_journal(path).ok


def test_bad_lines_in_the_middle_are_reported_not_fatal() -> None:
    good = [
        encode_record({"seq": i, "t_wall_s": 1.0, "t_mono_s": 2.0, "type": "request"})
        for i in range(2)
    ]
    data = (
        good[0]
        + b'{"seq": "x"}\n'
        + b"NaN\n"
        + b'{"seq":1,"t_wall_s":1,"t_mono_s":2,"type":"Bad"}\n'
        + good[1]
    )
    scan = scan_bytes(data)
    assert [r["seq"] for r in scan.records] == [0, 1]
    assert [b.line_no for b in scan.bad_lines] == [2, 3, 4]
    assert "seq = 'x'" in scan.bad_lines[0].reason
    assert "type = 'Bad'" in scan.bad_lines[2].reason
    assert not scan.torn_tail


def test_nan_payload_is_rejected_and_the_file_is_unchanged(tmp_path: Path) -> None:
    path = tmp_path / "j.jsonl"
    with Journal(path, fsync="never") as j:
        j.append("startup")
        before = path.read_bytes()
        with pytest.raises(JournalError, match=r"record\['pose'\]\['q_rad'\]\[1\] = nan"):
            j.append("request", {"pose": {"q_rad": np.array([0.1, np.nan, 0.3])}})
        with pytest.raises(JournalError, match="inf"):
            j.append("request", {"v": float("inf")})
        with pytest.raises(JournalError, match="not JSON serialisable"):
            j.append("request", {"v": object()})
        with pytest.raises(JournalError, match="reserved"):
            j.append("request", {"seq": 7})
        with pytest.raises(JournalError, match=r"\[a-z_\]\+"):
            j.append("Request")
        assert path.read_bytes() == before
        assert j.append("shutdown")["seq"] == 1  # rejections consumed no sequence number
    assert read_journal(path).ok


def test_second_writer_is_refused_while_the_first_holds_the_file(tmp_path: Path) -> None:
    path = tmp_path / "j.jsonl"
    with Journal(path, fsync="never") as j:
        with pytest.raises(JournalError, match="locked by another writer"):
            Journal(path, fsync="never")
        j.append("startup")
    with Journal(path, fsync="never") as j2:  # released on close
        assert j2.next_seq == 1
    j2.close()  # idempotent
    with pytest.raises(JournalError, match="closed"):
        j2.append("shutdown")


def test_unknown_fsync_policy_is_rejected(tmp_path: Path) -> None:
    with pytest.raises(JournalError, match="fsync policy 'sometimes'"):
        Journal(tmp_path / "j.jsonl", fsync="sometimes")
    assert Journal(tmp_path / "k.jsonl", fsync="always").fsync_policy is FsyncPolicy.ALWAYS


def test_concurrent_appends_get_unique_contiguous_seqs(tmp_path: Path) -> None:
    path = tmp_path / "j.jsonl"
    n_threads, per_thread = 8, 200
    got: list[list[int]] = [[] for _ in range(n_threads)]
    with Journal(path, fsync="never") as j:
        barrier = threading.Barrier(n_threads)

        def worker(k: int) -> None:
            barrier.wait()
            for i in range(per_thread):
                got[k].append(j.append("request", {"thread": k, "i": i})["seq"])

        threads = [threading.Thread(target=worker, args=(k,)) for k in range(n_threads)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    all_seqs = sorted(s for g in got for s in g)
    assert all_seqs == list(range(n_threads * per_thread))
    scan = read_journal(path)
    assert scan.ok and len(scan.records) == n_threads * per_thread
    # file order is seq order, and each thread's own records are in its order
    for k in range(n_threads):
        mine = [r["i"] for r in scan.records if r["thread"] == k]
        assert mine == list(range(per_thread))


WRITER = """
import sys
from service.journal import Journal
j = Journal(sys.argv[1])  # default policy: fsync every record
j.append("startup", {"pid_note": "child"})
print("ready", flush=True)
i = 0
while True:
    j.append("request", {"i": i, "blob": "x" * (i % 4000)})
    i += 1
"""


def test_kill_9_leaves_only_complete_parseable_lines(tmp_path: Path) -> None:
    path = tmp_path / "j.jsonl"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(path)],
        stdout=subprocess.PIPE,
        env=env,
        cwd=REPO,
    )
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == b"ready"
        deadline = time.monotonic() + 10.0
        while path.stat().st_size < 200_000 and time.monotonic() < deadline:
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL

    scan = read_journal(path)
    assert len(scan.records) > 10
    assert scan.seq_contiguous  # every record from 0 to the last, no gap
    # a torn tail is the only thing a kill may leave; every complete line is a record
    assert len(scan.bad_lines) <= 1
    if scan.bad_lines:
        assert scan.torn_tail and scan.bad_lines[0].reason.startswith("torn last line")
    assert [r["i"] for r in scan.records[1:]] == list(range(len(scan.records) - 1))

    with Journal(path, fsync="never") as j:  # the dead writer's lock is gone
        assert j.append("startup")["seq"] == scan.next_seq
    again = read_journal(path)
    assert not again.torn_tail and again.seq_contiguous


# --------------------------------------------------------------- storage failures (finding 7)


def _types(path: Path) -> list[str]:
    return [str(r["type"]) for r in read_journal(path).records]


def test_short_write_then_enospc_leaves_no_torn_line_in_the_middle(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # finding 7: with the disk full, the operation_result's write failed half-way and the
    # next record followed the torn half, in the middle of the journal
    path = tmp_path / "j.jsonl"
    fake = FaultyOS()
    monkeypatch.setattr(journal_mod, "os", fake)
    with Journal(path) as j:
        j.append("startup")
        whole = path.read_bytes()
        fake.write_fails.append(("half", errno.ENOSPC))
        with pytest.raises(JournalError) as failed:
            j.append("operation_result", {"operation_id": "0123456789ab", "result": "succeeded"})
        assert path.read_bytes() == whole  # the half line is gone: the file ends whole
        assert isinstance(failed.value, JournalUnavailable)
        assert failed.value.rolled_back and failed.value.record_type == "operation_result"
        noted = j.last_failure
        assert noted is failed.value and j.next_seq == 1
        j.append("state_transition", {"new": "FAULT"})  # space freed: writing works again
        assert j.last_failure is None
    scan = read_journal(path)
    assert scan.ok  # no bad line anywhere, seq contiguous
    assert _types(path) == ["startup", "journal_unavailable", "state_transition"]
    gap = scan.records[1]
    assert gap["lost_records"] == 1 and gap["lost_types"] == {"operation_result": 1}
    assert gap["first_failure"]["record_type"] == "operation_result"
    assert "No space left on device" in gap["first_failure"]["error"]


def test_the_error_names_the_path_the_record_type_and_the_os_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "j.jsonl"
    fake = FaultyOS()
    monkeypatch.setattr(journal_mod, "os", fake)
    with Journal(path, fsync="never") as j:
        fake.write_fails.append(("none", errno.ENOSPC))
        with pytest.raises(JournalUnavailable) as failed:
            j.append("operation_result")
    msg = str(failed.value)
    assert msg == (
        f"{path}: operation_result record not written: No space left on device "
        "(errno 28, ENOSPC); the file ends at its last whole record"
    )
    assert failed.value.path == path and failed.value.os_error.errno == errno.ENOSPC


def test_fsync_eio_takes_the_record_back_out(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # the bytes reached the page cache, but fsync says they may not reach the disk: the
    # record is not durable, so it is not in the journal (the caller was told it failed)
    path = tmp_path / "j.jsonl"
    fake = FaultyOS()
    monkeypatch.setattr(journal_mod, "os", fake)
    with Journal(path) as j:
        j.append("startup")
        whole = path.read_bytes()
        fake.fsync_fails.append(errno.EIO)
        with pytest.raises(JournalUnavailable, match=r"Input/output error \(errno 5, EIO\)"):
            j.append("operation_start", {"operation_id": "a"})
        assert path.read_bytes() == whole
        j.append("operation_start", {"operation_id": "b"})
    scan = read_journal(path)
    assert scan.ok and [r.get("operation_id") for r in scan.records] == [None, None, "b"]
    assert scan.records[1]["lost_types"] == {"operation_start": 1}


def test_a_failed_truncation_is_retried_before_anything_is_written(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "j.jsonl"
    fake = FaultyOS()
    monkeypatch.setattr(journal_mod, "os", fake)
    with Journal(path, fsync="never") as j:
        j.append("startup")
        whole = path.read_bytes()
        fake.write_fails.append(("half", errno.ENOSPC))
        fake.truncate_fails.append(errno.EIO)
        with pytest.raises(JournalUnavailable) as first:
            j.append("operation_result", {"result": "succeeded"})
        assert not first.value.rolled_back and "could not be truncated" in str(first.value)
        assert path.read_bytes() != whole  # the half line is still there: the tail is torn
        fake.truncate_fails.append(errno.EIO)
        size_torn = path.stat().st_size
        with pytest.raises(JournalUnavailable, match="state_transition record not written"):
            j.append("state_transition")  # nothing is appended after the torn line
        assert path.stat().st_size == size_torn
        j.append("shutdown")  # the truncation works now: the torn half goes first
    scan = read_journal(path)
    assert scan.ok and _types(path) == ["startup", "journal_unavailable", "shutdown"]
    assert scan.records[1]["lost_records"] == 2
    assert scan.records[1]["lost_types"] == {"operation_result": 1, "state_transition": 1}


def test_rejected_records_are_not_storage_failures(tmp_path: Path) -> None:
    with Journal(tmp_path / "j.jsonl", fsync="never") as j:
        with pytest.raises(JournalError) as bad:
            j.append("request", {"v": float("nan")})
        assert not isinstance(bad.value, JournalUnavailable) and j.last_failure is None


@pytest.fixture
def small_tmpfs(tmp_path: Path) -> Iterator[Path]:
    """A real 64 KiB tmpfs (root only), unmounted afterwards."""
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=64k,mode=0700", "tmpfs", str(mnt)],
        capture_output=True,
        text=True,
        check=False,
    )
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def _fill(directory: Path) -> Path:
    """Fill the file system of ``directory`` with one file, to the last byte."""
    filler = directory / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT)
    try:
        chunk = b"\0" * 4096
        while True:
            try:
                if os.write(fd, chunk) < len(chunk):
                    chunk = chunk[:1]
            except OSError as exc:
                assert exc.errno == errno.ENOSPC
                if len(chunk) == 1:
                    return filler
                chunk = chunk[:1]
    finally:
        os.close(fd)


def test_a_really_full_file_system_leaves_whole_records_and_recovers(small_tmpfs: Path) -> None:
    path = small_tmpfs / "journal.jsonl"
    with Journal(path) as j:
        j.append("startup")
        filler = _fill(small_tmpfs)
        failures: list[JournalUnavailable] = []
        for i in range(50):  # records that partly fit into the last page, then do not
            try:
                j.append("request", {"i": i, "blob": "x" * 1500})
            except JournalUnavailable as exc:
                failures.append(exc)
        assert len(failures) >= 40 and all(f.rolled_back for f in failures)
        assert failures[0].os_error.errno == errno.ENOSPC
        assert path.stat().st_size == j.size_bytes
        full = read_journal(path)
        assert full.ok  # every line whole while the disk is full
        filler.unlink()  # space freed
        j.append("operation_result", {"operation_id": "0123456789ab", "result": "succeeded"})
    scan = read_journal(path)
    assert scan.ok
    assert scan.records[-2]["type"] == "journal_unavailable"
    assert scan.records[-2]["lost_records"] == len(failures)
    assert scan.records[-1]["type"] == "operation_result"


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(
        st.tuples(
            st.sampled_from(["ok", "half", "none", "fsync", "half+trunc", "trunc"]),
            st.integers(0, 300),
        ),
        min_size=1,
        max_size=25,
    )
)
def test_any_mix_of_storage_failures_keeps_the_journal_whole(
    steps: list[tuple[str, int]],
) -> None:
    """Fault-injection property: after every append, failed or not, the file is exactly the
    records that were reported written (plus gap records), each line whole, and a torn tail
    exists only while a truncation is failing."""
    fake = FaultyOS()
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "j.jsonl"
        setattr(journal_mod, "os", fake)  # noqa: B010 (a module attribute, not typed)
        try:
            written: list[int] = []
            with Journal(path) as j:
                for k, (fault, size) in enumerate(steps):
                    if fault in ("half", "half+trunc"):
                        fake.write_fails.append(("half", errno.ENOSPC))
                    elif fault == "none":
                        fake.write_fails.append(("none", errno.ENOSPC))
                    elif fault == "fsync":
                        fake.fsync_fails.append(errno.EIO)
                    if fault in ("half+trunc", "trunc"):
                        fake.truncate_fails.append(errno.EIO)
                    owed = j._tail_dirty  # a truncation still owed: "trunc" fails it again
                    must_fail = fault in ("half", "none", "fsync", "half+trunc") or (
                        fault == "trunc" and owed
                    )
                    try:
                        rec = j.append("request", {"k": k, "blob": "y" * size})
                        written.append(k)
                        assert rec["k"] == k and not must_fail
                    except JournalUnavailable as exc:
                        assert must_fail and j.last_failure is exc
                    fake.write_fails.clear()
                    fake.fsync_fails.clear()
                    fake.truncate_fails.clear()
                    fake._raise_next = None
                    scan = read_journal(path)
                    assert scan.seq_contiguous
                    assert [r["k"] for r in scan.records if r["type"] == "request"] == written
                    assert len(scan.bad_lines) <= 1
                    if scan.bad_lines:  # only a torn *last* line, only while truncation fails
                        assert scan.torn_tail and j._tail_dirty
                        assert scan.bad_lines[0].line_no == len(scan.records) + 1
                    else:
                        assert not scan.torn_tail
                j.append("shutdown")
            assert read_journal(path).ok
        finally:
            setattr(journal_mod, "os", os)  # noqa: B010


# --------------------------------------------------------------- after kill -9 (finding 8)


def _ops_journal(path: Path) -> None:
    """A finished, a paused-then-killed, a running-then-killed and a realignment."""
    with Journal(path, fsync="never", wall_clock_s=FakeClock(1_765_584_000.0, 1.0)) as j:
        j.append("startup")
        j.append("operation_start", {"operation_id": "aaa", "kind": "plan", "plan_id": "p1"})
        j.append(
            "operation_result",
            {
                "operation_id": "aaa",
                "kind": "plan",
                "result": "succeeded",
                "reason": "trajectory completed; arm at the goal",
                "recording": recording_status("rec/aaa.rrd", enabled=True),
            },
        )
        j.append(
            "operation_start",
            {"operation_id": "bbb", "kind": "plan", "plan_id": "p2", "recording": "rec/b.rrd"},
        )
        j.append("operation_progress", {"operation_id": "bbb", "progress": 0.25})
        j.append("operation_paused", {"operation_id": "bbb", "progress": 0.4, "reason": "p"})
        j.append("operation_start", {"operation_id": "ccc", "kind": "realign"})


def test_interrupted_operations_are_those_started_without_an_end(tmp_path: Path) -> None:
    path = tmp_path / "j.jsonl"
    _ops_journal(path)
    found = interrupted_operations(read_journal(path))
    assert [o.operation_id for o in found] == ["bbb", "ccc"]
    b, c = found
    assert (b.kind, b.plan_id, b.start_seq, b.start_t_wall_s) == ("plan", "p2", 3, 1_765_584_004.0)
    assert (b.last_progress, b.last_progress_seq) == (0.4, 5)
    assert (b.last_record_type, b.last_seq, b.recording) == ("operation_paused", 5, "rec/b.rrd")
    assert (c.kind, c.last_progress, c.recording, c.last_record_type) == (
        "realign",
        None,
        None,
        "operation_start",
    )
    payload = b.record_payload()
    assert payload["result"] == "interrupted" and payload["last_progress"] == 0.4
    assert "last progress 40% (seq 5)" in payload["reason"]
    with Journal(path, fsync="never") as j:  # what the restarted service does
        j.append("startup")
        for op in found:
            j.append("operation_interrupted", op.record_payload())
    assert interrupted_operations(read_journal(path)) == []


KILLED_SERVICE = """
import sys
from service.journal import Journal
j = Journal(sys.argv[1])
j.append("startup")
j.append("operation_start", {"operation_id": "0123456789ab", "kind": "plan",
                             "plan_id": "p", "recording": "rec/x.rrd"})
i = 0
while True:
    j.append("operation_progress", {"operation_id": "0123456789ab", "progress": min(i / 1e6, 1)})
    if i == 5:
        print("ready", flush=True)
    i += 1
"""


def test_after_kill_9_the_restart_finds_the_operation_and_its_last_progress(
    tmp_path: Path,
) -> None:
    path = tmp_path / "j.jsonl"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [sys.executable, "-c", KILLED_SERVICE, str(path)], stdout=subprocess.PIPE, env=env
    )
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == b"ready"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=10)
    with Journal(path, fsync="never") as j:
        found = interrupted_operations(j.scan)
        last = [r for r in j.scan.records if r["type"] == "operation_progress"][-1]
        assert len(found) == 1 and found[0].operation_id == "0123456789ab"
        assert found[0].last_progress == last["progress"] and found[0].last_seq == last["seq"]
        assert found[0].recording == "rec/x.rrd"
        j.append("operation_interrupted", found[0].record_payload())
    (entry,) = operations(read_journal(path))
    assert (entry.status, entry.result) == ("interrupted", "interrupted")


def test_operations_lists_start_end_result_and_reason(tmp_path: Path) -> None:
    path = tmp_path / "j.jsonl"
    _ops_journal(path)
    entries = operations(read_journal(path))
    assert [(e.operation_id, e.status, e.result) for e in entries] == [
        ("aaa", "finished", "succeeded"),
        ("bbb", "open", None),
        ("ccc", "open", None),
    ]
    a = entries[0]
    assert (a.start_t_wall_s, a.end_t_wall_s) == (1_765_584_002.0, 1_765_584_003.0)
    assert a.reason == "trajectory completed; arm at the goal"
    assert (a.recording, a.recording_status) == ("rec/aaa.rrd", "complete")
    assert a.to_json()["start"] == "2025-12-13T00:00:02.000Z"
    assert entries[1].last_progress == 0.4 and entries[1].recording == "rec/b.rrd"
    # a restart that did not (yet) write operation_interrupted still shows them interrupted
    with Journal(path, fsync="never") as j:
        j.append("startup")
    later = operations(read_journal(path))
    assert [e.status for e in later] == ["finished", "interrupted", "interrupted"]
    assert "service restarted (startup at seq 7)" in later[1].reason
    assert later[1].end_seq == 7


def test_recording_status_names_a_recording_failure() -> None:
    assert recording_status("r.rrd", enabled=True) == {
        "path": "r.rrd",
        "status": "complete",
        "reason": "recorded",
    }
    assert recording_status(None, enabled=False)["status"] == "off"
    failed = recording_status("r.rrd", enabled=True, errors=["log_cycle: ENOSPC", "close: x"])
    assert failed["status"] == "failed"
    assert failed["reason"] == "recording incomplete: log_cycle: ENOSPC (and 1 more)"
    none = recording_status(None, enabled=True, errors=["cannot create r.rrd: ENOSPC"])
    assert none == {
        "path": None,
        "status": "failed",
        "reason": "no recording: cannot create r.rrd: ENOSPC",
    }


# --------------------------------------------------------------- saroa journal


def test_saroa_journal_lists_operations_for_people_and_as_json(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from service.cli import app

    path = tmp_path / "j.jsonl"
    _ops_journal(path)
    with path.open("ab") as f:
        f.write(b"garbage\n")
    runner = CliRunner()
    out = runner.invoke(app, ["journal", "--journal", str(path), "--json"])
    assert out.exit_code == 0, out.output
    data = json.loads(out.stdout)
    assert [o["operation_id"] for o in data["operations"]] == ["aaa", "bbb", "ccc"]
    first = data["operations"][0]
    assert {k: first[k] for k in ("start", "end", "result", "reason")} == {
        "start": "2025-12-13T00:00:02.000Z",
        "end": "2025-12-13T00:00:03.000Z",
        "result": "succeeded",
        "reason": "trajectory completed; arm at the goal",
    }
    assert data["records"] == 7 and data["bad_lines"][0]["line_no"] == 8

    text = runner.invoke(app, ["journal", "--journal", str(path)])
    assert text.exit_code == 0, text.output
    lines = text.stdout.splitlines()
    assert lines[0].startswith(f"{path}: 7 records, 3 operations (0 interrupted, 2 open)")
    assert any("1 bad line" in x for x in lines)
    row = next(x for x in lines if x.startswith("aaa"))
    assert "2025-12-13 00:00:02" in row and "succeeded" in row and "arm at the goal" in row

    missing = runner.invoke(app, ["journal", "--journal", str(tmp_path / "none.jsonl")])
    assert missing.exit_code == 2 and "does not exist" in missing.output


def test_saroa_journal_defaults_to_the_settings_journal_path(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from typer.testing import CliRunner

    from service.cli import app

    path = tmp_path / "from-env.jsonl"
    _ops_journal(path)
    monkeypatch.setenv("SAROA_JOURNAL_PATH", str(path))
    out = CliRunner().invoke(app, ["journal", "--json"])
    assert out.exit_code == 0, out.output
    assert json.loads(out.stdout)["journal"] == str(path)
