"""``unixcan``: a CAN bus between processes of one machine, over Unix datagram sockets.

A python-can backend (``can.Bus(interface="unixcan", channel=DIR)``, registered under the
``can.interface`` entry point) for the embedded default, where the simulated drives run in a
process of their own: python-can's ``virtual`` bus lives inside one interpreter, there is no
SocketCAN in this kernel, and ``udp_multicast`` needs multicast, which is not allowed here.

The channel is a directory. Every bus instance listens on one ``SOCK_SEQPACKET`` socket
``DIR/<pid>-<n>-<random>.sock`` in it; a frame sent is one message on a connection to every
other listener in the directory (CAN is a broadcast bus; like SocketCAN, a sender does not
receive its own frames unless ``receive_own_messages``). The peer list is re-read when the
directory's mtime changes (one ``stat`` per send); connections are made on first use, and a
peer that refuses (its process died; the file stays behind after kill -9) is dropped and its
file removed. Sequenced packets, not datagrams: an unconnected Unix datagram socket queues
at most ``net.unix.max_dgram_qlen`` datagrams per receiver, 10 on this kernel, which a
receiver 2 ms late at 500 Hz already exceeds; a connection's queue is bounded by the
sender's socket memory instead (``SNDBUF_BYTES``, about 1300 frames).

Semantics that match a real bus closely enough for the product's figures:

* **A send never blocks.** Each message goes out with ``MSG_DONTWAIT``; a peer whose
  queue is full (a process stalled for hundreds of cycles) loses that frame, as a CAN
  controller's overflowing receive FIFO would; ``tx_dropped`` counts them. The sender's
  cycle is never held by a receiver.
* **Order is kept** per sender (Unix sequenced-packet sockets are reliable and ordered);
  frames of different senders interleave as they are read.
* **Wire format** (:func:`encode_frame`, 24 bytes, little endian): arbitration id u32,
  flags u8 (1 extended, 2 remote, 4 error frame), dlc u8, 2 pad bytes, data 8 bytes, the
  sender's ``time.monotonic()`` f64. Received frames are stamped with the receiver's
  ``time.time()`` (as python-can's other backends stamp receive time).

The directory should be private to the user (the control process makes it 0700): anyone who
can write in it can put frames on the bus.
"""

from __future__ import annotations

import contextlib
import errno
import itertools
import os
import secrets
import select
import socket
import struct
import threading
import time
from pathlib import Path
from typing import Any

from can import BusABC, Message
from can.exceptions import CanInitializationError, CanOperationError

FRAME = struct.Struct("<IBBxx8sd")
"""One frame on the wire: id, flags, dlc, pad, data[8], sender's monotonic time."""
FLAG_EXTENDED, FLAG_REMOTE, FLAG_ERROR = 1, 2, 4
SOCKET_SUFFIX = ".sock"
SNDBUF_BYTES = 1 << 20
"""Send buffer asked for per connection (the kernel may cap it at ``wmem_max``): it bounds
the frames queued toward one peer (each is charged about 770 bytes)."""
LISTEN_BACKLOG = 16
_COUNTER = itertools.count()


def encode_frame(msg: Message, t_s: float | None = None) -> bytes:
    """One classical CAN frame as a 24-byte datagram (see the module's wire format)."""
    data = bytes(msg.data)
    if len(data) > 8:
        raise ValueError(f"CAN data length {len(data)} > 8 bytes (classical CAN)")
    flags = (
        (FLAG_EXTENDED if msg.is_extended_id else 0)
        | (FLAG_REMOTE if msg.is_remote_frame else 0)
        | (FLAG_ERROR if msg.is_error_frame else 0)
    )
    dlc = msg.dlc if msg.is_remote_frame else len(data)
    return FRAME.pack(
        msg.arbitration_id,
        flags,
        dlc,
        data.ljust(8, b"\0"),
        time.monotonic() if t_s is None else t_s,
    )


def decode_frame(buf: bytes, channel: str | None = None) -> Message | None:
    """The frame of one datagram, or None if it is not one (wrong size, dlc > 8)."""
    if len(buf) != FRAME.size:
        return None
    arb, flags, dlc, data, _t = FRAME.unpack(buf)
    if dlc > 8:
        return None
    remote = bool(flags & FLAG_REMOTE)
    return Message(
        timestamp=time.time(),
        arbitration_id=arb,
        is_extended_id=bool(flags & FLAG_EXTENDED),
        is_remote_frame=remote,
        is_error_frame=bool(flags & FLAG_ERROR),
        dlc=dlc,
        data=b"" if remote else data[:dlc],
        channel=channel,
        is_rx=True,
    )


class UnixCanBus(BusABC):
    """One node's handle on a ``unixcan`` bus (see the module docstring).

    ``channel``: the bus directory (created, mode 0700, if missing). ``receive_own_messages``:
    also deliver this handle's own frames to it. Other keyword arguments (``bitrate``, ...)
    are accepted and ignored, as the ``virtual`` backend does.
    """

    def __init__(
        self,
        channel: Any = None,
        *,
        receive_own_messages: bool = False,
        can_filters: Any = None,
        **kwargs: Any,
    ) -> None:
        if channel is None or not str(channel):
            raise CanInitializationError("unixcan needs a channel: the bus directory")
        self._dir = Path(str(channel))
        try:
            self._dir.mkdir(mode=0o700, parents=True, exist_ok=True)
        except OSError as exc:
            raise CanInitializationError(f"unixcan: cannot create {self._dir}: {exc}") from exc
        name = f"{os.getpid()}-{next(_COUNTER)}-{secrets.token_hex(4)}{SOCKET_SUFFIX}"
        self._path = self._dir / name
        if len(os.fsencode(self._path)) >= 107:
            raise CanInitializationError(
                f"unixcan: socket path {self._path} is {len(os.fsencode(self._path))} bytes "
                "long; Unix socket paths must be under 108 bytes (use a shorter directory)"
            )
        self._listener = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            self._listener.bind(str(self._path))
            self._listener.listen(LISTEN_BACKLOG)
        except OSError as exc:
            self._listener.close()
            raise CanInitializationError(f"unixcan: cannot bind {self._path}: {exc}") from exc
        self._listener.setblocking(False)
        self._receive_own = receive_own_messages
        self._own: list[bytes] = []
        self._out: dict[str, socket.socket] = {}
        self._in: list[socket.socket] = []
        self._rr = 0
        self._dir_mtime_ns = -1
        self._lock = threading.Lock()
        self._open = True
        self.tx_dropped = 0
        """Frames a full peer queue did not take (that peer lost them)."""
        self.tx_frames = 0
        self.channel_info = f"unixcan bus {self._dir}"
        super().__init__(channel=str(channel), can_filters=can_filters, **kwargs)

    @property
    def path(self) -> Path:
        """This handle's own socket file."""
        return self._path

    def _refresh_peers(self) -> None:
        try:
            mtime = os.stat(self._dir).st_mtime_ns
        except OSError:
            return
        if mtime == self._dir_mtime_ns:
            return
        self._dir_mtime_ns = mtime
        own = self._path.name
        try:
            names = {str(self._dir / n) for n in os.listdir(self._dir) if n.endswith(SOCKET_SUFFIX)}
        except OSError:
            return
        names.discard(str(self._path))
        del own
        for p in list(self._out):
            if p not in names:
                with contextlib.suppress(OSError):
                    self._out.pop(p).close()
        for p in sorted(names - set(self._out)):
            conn = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
            conn.setblocking(False)
            try:
                conn.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SNDBUF_BYTES)
                conn.connect(p)
            except OSError as exc:
                conn.close()
                if exc.errno in (errno.ECONNREFUSED, errno.ENOENT) and _refuses(p):
                    with contextlib.suppress(OSError):
                        os.unlink(p)  # a dead node's file
                continue
            self._out[p] = conn

    def send(self, msg: Message, timeout: float | None = None) -> None:
        """Send one frame to every peer; never blocks (see the module docstring).

        Raises ``CanOperationError`` only when the bus was shut down or the frame is not a
        classical CAN frame.
        """
        del timeout  # never blocks
        if not self._open:
            raise CanOperationError("unixcan: the bus was shut down")
        try:
            buf = encode_frame(msg)
        except ValueError as exc:
            raise CanOperationError(f"unixcan: {exc}") from exc
        with self._lock:
            self._refresh_peers()
            gone: list[str] = []
            for p, conn in self._out.items():
                try:
                    conn.send(buf, socket.MSG_DONTWAIT)
                except BlockingIOError:
                    self.tx_dropped += 1
                except OSError:
                    gone.append(p)  # the peer closed (its process ended)
            for p in gone:
                with contextlib.suppress(OSError):
                    self._out.pop(p).close()
            if gone:
                self._dir_mtime_ns = -1  # look again next time (a restarted peer)
            self.tx_frames += 1
            if self._receive_own:
                self._own.append(buf)

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            conn.setblocking(False)
            self._in.append(conn)

    def _try_read(self) -> bytes | None:
        if self._own:
            with self._lock:
                if self._own:
                    return self._own.pop(0)
        n = len(self._in)
        for step in range(n):
            i = (self._rr + step) % n
            conn = self._in[i]
            try:
                buf = conn.recv(64)
            except BlockingIOError:
                continue
            except OSError:
                buf = b""
            if not buf:  # the peer closed
                conn.close()
                del self._in[i]
                self._rr = 0
                return self._try_read()
            self._rr = (i + 1) % max(len(self._in), 1)
            return buf
        return None

    def _recv_internal(self, timeout: float | None) -> tuple[Message | None, bool]:
        if not self._open:
            raise CanOperationError("unixcan: the bus was shut down")
        deadline = None if timeout is None else time.monotonic() + max(timeout, 0.0)
        while True:
            buf = self._try_read()
            if buf is not None:
                msg = decode_frame(buf, self.channel_info)
                if msg is not None:
                    return msg, False
                continue  # not a frame: ignore it, as a controller ignores a malformed one
            wait = None if deadline is None else deadline - time.monotonic()
            if wait is not None and wait <= 0:
                return None, False
            try:
                ready, _, _ = select.select([self._listener, *self._in], [], [], wait)
            except (OSError, ValueError) as exc:  # closed under us by shutdown()
                raise CanOperationError(f"unixcan: select failed: {exc}") from exc
            if not ready:
                return None, False
            if self._listener in ready:
                self._accept()

    def fileno(self) -> int:
        return self._listener.fileno()

    def shutdown(self) -> None:
        """Close every connection and the listener, and remove its file; idempotent."""
        if not self._open:
            return
        self._open = False
        super().shutdown()
        with self._lock:
            for conn in [*self._out.values(), *self._in, self._listener]:
                with contextlib.suppress(OSError):
                    conn.close()
            self._out.clear()
            self._in.clear()
        with contextlib.suppress(OSError):
            os.unlink(self._path)


def _refuses(path: str) -> bool:
    """True if nobody listens on the socket file ``path`` (a stale file)."""
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    try:
        probe.connect(path)
    except ConnectionRefusedError:
        return True
    except OSError:
        return False
    finally:
        probe.close()
    return False
