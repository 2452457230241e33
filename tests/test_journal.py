"""The durable journal: round trip, sequence across reopen, torn tails, kill -9, NaN, threads."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from service.journal import (
    FsyncPolicy,
    Journal,
    JournalError,
    encode_record,
    read_journal,
    scan_bytes,
)

REPO = Path(__file__).resolve().parents[1]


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


def test_torn_tail_is_reported_and_next_record_starts_on_a_fresh_line(tmp_path: Path) -> None:
    path = tmp_path / "j.jsonl"
    with Journal(path, fsync="never") as j:
        j.append("startup")
        j.append("request", {"op": "a"})
    whole = encode_record({"seq": 2, "t_wall_s": 1.0, "t_mono_s": 2.0, "type": "request"})
    with path.open("ab") as f:
        f.write(whole[:25])  # what a kill -9 mid-write could leave
    scan = read_journal(path)
    assert scan.torn_tail and len(scan.records) == 2 and scan.next_seq == 2
    assert len(scan.bad_lines) == 1 and scan.bad_lines[0].line_no == 3
    assert scan.bad_lines[0].reason.startswith("torn last line")
    assert not scan.ok

    with Journal(path, fsync="never") as j:
        assert j.scan.torn_tail
        assert j.append("safety_event", {"text": "after the tear"})["seq"] == 2
        j.append("shutdown")
    data = path.read_bytes()
    assert data.endswith(b"\n")
    lines = data.split(b"\n")[:-1]
    assert lines[2] == whole[:25]  # evidence kept, on its own line
    assert [json.loads(lines[i])["seq"] for i in (0, 1, 3, 4)] == [0, 1, 2, 3]
    after = read_journal(path)
    assert not after.torn_tail and after.seq_contiguous
    assert [b.line_no for b in after.bad_lines] == [3]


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
