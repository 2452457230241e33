"""The ``unixcan`` inter-process CAN transport: broadcast, order, never blocking, stale peers."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import can
import pytest

from drivers.base import open_bus
from drivers.unixcan import FRAME, UnixCanBus, decode_frame, encode_frame


def _msg(i: int, data: bytes = b"\x01\x02") -> can.Message:
    return can.Message(arbitration_id=i, data=data, is_extended_id=False)


def test_golden_frame_bytes() -> None:
    m = can.Message(arbitration_id=0x201, data=bytes([1, 2, 3, 4, 0x0F, 0]), is_extended_id=False)
    buf = encode_frame(m, t_s=1.5)
    assert len(buf) == FRAME.size == 24
    assert buf[:4] == (0x201).to_bytes(4, "little")
    assert buf[4] == 0 and buf[5] == 6
    assert buf[8:14] == bytes([1, 2, 3, 4, 0x0F, 0])
    back = decode_frame(buf)
    assert back is not None and back.arbitration_id == 0x201 and bytes(back.data) == m.data
    assert decode_frame(buf[:-1]) is None  # not a frame: ignored


def test_broadcast_in_order_not_to_self(tmp_path: Path) -> None:
    a = open_bus("unixcan", str(tmp_path))
    b = UnixCanBus(str(tmp_path))
    c = can.Bus(interface="unixcan", channel=str(tmp_path))  # the python-can entry point
    try:
        for i in range(50):
            a.send(_msg(0x100 + i))
        for bus in (b, c):
            got = [bus.recv(1.0) for _ in range(50)]
            assert [m.arbitration_id for m in got if m is not None] == [
                0x100 + i for i in range(50)
            ]
        assert a.recv(0.05) is None  # a sender does not hear itself
    finally:
        for bus in (a, b, c):
            bus.shutdown()
    assert not list(tmp_path.glob("*.sock"))  # shutdown removes each handle's socket file


def test_send_never_blocks_a_full_peer_loses_frames(tmp_path: Path) -> None:
    a = UnixCanBus(str(tmp_path))
    stalled = UnixCanBus(str(tmp_path))  # never reads
    try:
        t0 = time.monotonic()
        for i in range(5000):
            a.send(_msg(i & 0x7FF))
        assert time.monotonic() - t0 < 5.0  # generous: the point is that it returns at all
        assert a.tx_dropped > 0
        assert a.tx_frames == 5000
    finally:
        a.shutdown()
        stalled.shutdown()


def test_stale_socket_of_a_killed_process_is_dropped(tmp_path: Path) -> None:
    """A peer killed with -9 leaves its socket file; the next send drops and removes it."""
    code = textwrap.dedent(
        f"""
        import time
        from drivers.unixcan import UnixCanBus
        b = UnixCanBus({str(tmp_path)!r})
        print(b.path, flush=True)
        time.sleep(60)
        """
    )
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert p.stdout is not None
    path = Path(p.stdout.readline().strip())
    p.kill()
    p.wait(5)
    assert path.exists()
    a = UnixCanBus(str(tmp_path))
    try:
        a.send(_msg(1))
        assert not path.exists()
    finally:
        a.shutdown()


def test_between_processes(tmp_path: Path) -> None:
    code = textwrap.dedent(
        f"""
        from drivers.unixcan import UnixCanBus
        import can
        b = UnixCanBus({str(tmp_path)!r})
        print("ready", flush=True)
        for _ in range(20):
            m = b.recv(5.0)
            b.send(can.Message(arbitration_id=m.arbitration_id + 1, data=m.data,
                               is_extended_id=False))
        b.shutdown()
        """
    )
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert p.stdout is not None
    a = UnixCanBus(str(tmp_path))
    try:
        assert p.stdout.readline().strip() == "ready"
        for i in range(20):
            a.send(_msg(0x200 + 2 * i, bytes([i])))
            m = a.recv(5.0)
            assert (
                m is not None and m.arbitration_id == 0x201 + 2 * i and bytes(m.data) == bytes([i])
            )
    finally:
        a.shutdown()
        p.wait(10)


def test_junk_datagram_is_ignored(tmp_path: Path) -> None:
    a = UnixCanBus(str(tmp_path))
    try:
        s = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        s.connect(str(a.path))
        s.send(b"junk")
        assert a.recv(0.1) is None
        s.close()
    finally:
        a.shutdown()


def test_path_too_long_is_refused(tmp_path: Path) -> None:
    deep = tmp_path / ("d" * 100)
    with pytest.raises(can.CanInitializationError, match="under 108 bytes"):
        UnixCanBus(str(deep))
    assert os.path.isdir(deep)
