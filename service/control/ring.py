"""The per-cycle telemetry ring: bounded, lock-free, one producer, one consumer, in shared
memory.

The control process writes one slot per cycle (:meth:`TelemetryRing.write`); the service
drains them (:meth:`TelemetryRing.drain`). Nothing is shared but the mapped file: no lock,
no pipe, no syscall per slot. The producer never waits:

* **Full ring: drop and count.** The producer writes slot ``w`` only while ``w - r <
  capacity`` (``r``: the consumer's published read count); otherwise it drops the slot and
  counts it (``dropped`` in the header), so a consumer that stalls loses the newest
  telemetry, never a cycle of the loop.
* **Per-slot sequence numbers** detect a torn read: slot ``i = w % capacity`` holds
  ``seq = 2 w + 1`` while it is written and ``2 w + 2`` once complete. The consumer copies
  the slots ``[r, w)``, then reads their sequence numbers again, and keeps a slot only if
  both reads say ``2 k + 2`` for its own ``k``; anything else (a write in progress, a
  slot overwritten by a lap) is counted ``torn`` and skipped. With one producer and one
  consumer following the protocol no read is torn; the check is the proof, and catches a
  second consumer, a consumer restarted with a stale count, or a bug.
* **Publication order**: the producer stores the payload, then the even sequence number,
  then the write count; the consumer stores its read count only after its copy. Each store
  is a separate numpy call (a compiler barrier in CPython), and x86-64 keeps stores in
  order (TSO). On a weakly ordered CPU the sequence check still rejects a torn slot.

Layout of the mapped file (little endian): a 128-byte header (``magic``, ``version``,
``capacity``, ``slot_bytes``, then the producer's ``write_count`` and ``dropped`` at
offset 16/24 and the consumer's ``read_count`` on its own cache line at 64), then
``capacity`` slots of :data:`SLOT_DTYPE`.
"""

from __future__ import annotations

import contextlib
import mmap
import os
import secrets
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from service.control.interface import TelemetryBatch

MAGIC = 0x53_41_52_4F_41_52_4E_47  # "SAROARNG"
VERSION = 1
HEADER_BYTES = 128
RING_SLOTS = 16384
"""Slots of the service's ring: 65 s at 250 Hz, 33 s at 500 Hz of segment cycles."""

_H_MAGIC, _H_META, _H_WRITE, _H_DROPPED, _H_READ = 0, 1, 2, 3, 8  # uint64 word indices

SLOT_DTYPE = np.dtype(
    [
        ("seq", "<u8"),
        ("t_s", "<f8"),
        ("cycle", "<i8"),
        ("sync_index", "<i8"),
        ("setpoint_rad", "<f8", (5,)),
        ("measured_rad", "<f8", (5,)),
        ("measured_qd_rad_s", "<f8", (5,)),
        ("pivot_error_mm", "<f8"),
        ("clearance_mm", "<f8"),
        ("lateness_s", "<f8"),
        ("kind", "i1"),
        ("severity", "i1"),
        ("segment_id", "S32"),
    ],
    align=True,
)
"""One cycle. ``seq`` first; the rest is the payload (see :class:`TelemetryBatch`)."""
PAYLOAD_FIELDS = tuple(n for n in SLOT_DTYPE.names or () if n != "seq")


def ring_bytes(capacity: int) -> int:
    return HEADER_BYTES + capacity * SLOT_DTYPE.itemsize


def default_ring_dir() -> Path:
    """``/dev/shm`` where it exists (memory, never written back to a disk), else the temp dir."""
    shm = Path("/dev/shm")
    return (
        shm if shm.is_dir() and os.access(shm, os.W_OK) else Path(os.environ.get("TMPDIR", "/tmp"))
    )


@dataclass
class _Views:
    header: NDArray[np.uint64]
    slots: NDArray[np.void]
    seq: NDArray[np.uint64]


class TelemetryRing:
    """One end of the ring (see the module docstring). Make the producer's end with
    :meth:`create` (it owns the file and removes it on :meth:`close`), the consumer's with
    :meth:`attach`. Not thread-safe at either end: one producer thread, one consumer
    thread."""

    def __init__(self, path: Path, mm: mmap.mmap, capacity: int, *, owner: bool) -> None:
        self.path = path
        self._mm = mm
        self.capacity = capacity
        self.owner = owner
        header = np.ndarray((HEADER_BYTES // 8,), dtype="<u8", buffer=mm, offset=0)
        slots = np.ndarray((capacity,), dtype=SLOT_DTYPE, buffer=mm, offset=HEADER_BYTES)
        self._v = _Views(header, slots, slots["seq"])
        self._w = int(header[_H_WRITE])
        self._dropped = int(header[_H_DROPPED])
        self._r = int(header[_H_READ])
        self._seen_dropped = self._dropped
        self._rec = np.zeros(1, dtype=SLOT_DTYPE)
        self._closed = False

    # ------------------------------------------------------------------ opening
    @classmethod
    def create(cls, capacity: int = RING_SLOTS, directory: Path | None = None) -> TelemetryRing:
        """A new ring file (mode 0600) of ``capacity`` slots, zeroed; the producer's end."""
        if capacity < 1:
            raise ValueError(f"ring capacity {capacity} must be >= 1")
        d = directory if directory is not None else default_ring_dir()
        path = d / f"saroa-ring-{os.getpid()}-{secrets.token_hex(6)}"
        size = ring_bytes(capacity)
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_RDWR, 0o600)
        try:
            os.ftruncate(fd, size)
            mm = mmap.mmap(fd, size, mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE)
        finally:
            os.close(fd)
        header = np.ndarray((HEADER_BYTES // 8,), dtype="<u8", buffer=mm, offset=0)
        header[_H_META] = VERSION | (capacity << 16) | (SLOT_DTYPE.itemsize << 40)
        header[_H_MAGIC] = MAGIC
        del header
        return cls(path, mm, capacity, owner=True)

    @classmethod
    def attach(cls, path: str | Path) -> TelemetryRing:
        """The consumer's end of an existing ring; ``ValueError`` if the file is not one."""
        p = Path(path)
        fd = os.open(p, os.O_RDWR)
        try:
            size = os.fstat(fd).st_size
            if size < HEADER_BYTES:
                raise ValueError(f"{p}: {size} bytes is not a telemetry ring")
            mm = mmap.mmap(fd, size, mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE)
        finally:
            os.close(fd)
        header = np.ndarray((HEADER_BYTES // 8,), dtype="<u8", buffer=mm, offset=0)
        meta = int(header[_H_META])
        version, capacity, slot = meta & 0xFFFF, (meta >> 16) & 0xFFFFFF, meta >> 40
        magic = int(header[_H_MAGIC])
        del header  # no buffer export may outlive the map
        why = ""
        if magic != MAGIC or version != VERSION or slot != SLOT_DTYPE.itemsize:
            why = (
                f"{p}: not a version-{VERSION} telemetry ring (magic 0x{magic:X}, "
                f"version {version}, slot {slot} bytes, expected {SLOT_DTYPE.itemsize})"
            )
        elif size < ring_bytes(capacity):
            why = f"{p}: {size} bytes, a {capacity}-slot ring needs {ring_bytes(capacity)}"
        if why:
            mm.close()
            raise ValueError(why)
        return cls(p, mm, capacity, owner=False)

    # ------------------------------------------------------------------ producer
    @property
    def dropped(self) -> int:
        """Slots dropped because the ring was full, since it was created."""
        return int(self._v.header[_H_DROPPED])

    @property
    def written(self) -> int:
        """Slots written since the ring was created."""
        return int(self._v.header[_H_WRITE])

    def write(
        self,
        *,
        t_s: float,
        cycle: int,
        sync_index: int,
        kind: int,
        setpoint_rad: NDArray[np.float64] | None,
        measured_rad: NDArray[np.float64],
        measured_qd_rad_s: NDArray[np.float64],
        pivot_error_mm: float,
        clearance_mm: float,
        lateness_s: float,
        severity: int,
        segment_id: bytes,
    ) -> bool:
        """Write one slot; False (and ``dropped`` + 1) when the ring is full. Never blocks,
        never raises for values (NaN is stored as NaN)."""
        v = self._v
        w = self._w
        if w - int(v.header[_H_READ]) >= self.capacity:
            self._dropped += 1
            v.header[_H_DROPPED] = self._dropped
            return False
        rec = self._rec
        rec["t_s"] = t_s
        rec["cycle"] = cycle
        rec["sync_index"] = sync_index
        if setpoint_rad is None:
            rec["setpoint_rad"] = np.nan
        else:
            rec["setpoint_rad"] = setpoint_rad
        rec["measured_rad"] = measured_rad
        rec["measured_qd_rad_s"] = measured_qd_rad_s
        rec["pivot_error_mm"] = pivot_error_mm
        rec["clearance_mm"] = clearance_mm
        rec["lateness_s"] = lateness_s
        rec["kind"] = kind
        rec["severity"] = severity
        rec["segment_id"] = segment_id
        i = w % self.capacity
        v.seq[i] = 2 * w + 1
        rec["seq"] = 2 * w + 1
        v.slots[i] = rec[0]
        v.seq[i] = 2 * w + 2
        self._w = w + 1
        v.header[_H_WRITE] = self._w
        return True

    # ------------------------------------------------------------------ consumer
    def drain(self, max_slots: int | None = None) -> TelemetryBatch:
        """Copy out the slots written since the last drain (at most ``max_slots``), oldest
        first, and free them for the producer."""
        v = self._v
        w = int(v.header[_H_WRITE])
        r = self._r
        if w - r > self.capacity:  # a consumer with a stale count: only the last lap exists
            r = w - self.capacity
        n = w - r if max_slots is None else min(w - r, max_slots)
        ks = np.arange(r, r + n, dtype=np.uint64)
        idx = (ks % np.uint64(self.capacity)).astype(np.intp)
        s1 = v.seq[idx].copy()
        data = v.slots[idx].copy()
        s2 = v.seq[idx].copy()
        good = (s1 == 2 * ks + 2) & (s2 == s1)
        torn = int(n - int(np.count_nonzero(good)))
        data = data[good]
        self._r = r + n
        v.header[_H_READ] = self._r
        dropped_total = int(v.header[_H_DROPPED])
        dropped = dropped_total - self._seen_dropped
        self._seen_dropped = dropped_total
        return batch_from_slots(data, dropped=dropped, torn=torn)

    def close(self) -> None:
        """Unmap; the producer's end also removes the file. Idempotent."""
        if self._closed:
            return
        self._closed = True
        del self._v, self._rec
        with contextlib.suppress(BufferError):
            self._mm.close()
        if self.owner:
            with contextlib.suppress(OSError):
                os.unlink(self.path)


def batch_from_slots(data: NDArray[np.void], *, dropped: int = 0, torn: int = 0) -> TelemetryBatch:
    """A :class:`TelemetryBatch` of copied slots."""
    return TelemetryBatch(
        t_s=np.asarray(data["t_s"], dtype=np.float64),
        segment_id=np.char.decode(np.asarray(data["segment_id"]), "ascii").astype(np.str_),
        cycle=np.asarray(data["cycle"], dtype=np.int64),
        sync_index=np.asarray(data["sync_index"], dtype=np.int64),
        kind=np.asarray(data["kind"], dtype=np.int8),
        setpoint_rad=np.asarray(data["setpoint_rad"], dtype=np.float64).reshape(-1, 5),
        measured_rad=np.asarray(data["measured_rad"], dtype=np.float64).reshape(-1, 5),
        measured_qd_rad_s=np.asarray(data["measured_qd_rad_s"], dtype=np.float64).reshape(-1, 5),
        pivot_error_mm=np.asarray(data["pivot_error_mm"], dtype=np.float64),
        clearance_mm=np.asarray(data["clearance_mm"], dtype=np.float64),
        lateness_s=np.asarray(data["lateness_s"], dtype=np.float64),
        severity=np.asarray(data["severity"], dtype=np.int8),
        dropped=dropped,
        torn=torn,
    )


def empty_batch() -> TelemetryBatch:
    return batch_from_slots(np.zeros(0, dtype=SLOT_DTYPE))


def concat_batches(batches: list[TelemetryBatch]) -> TelemetryBatch:
    """Several drains as one batch, in order (``dropped`` and ``torn`` add up)."""
    if not batches:
        return empty_batch()
    cat = np.concatenate
    return TelemetryBatch(
        t_s=cat([b.t_s for b in batches]),
        segment_id=cat([b.segment_id for b in batches]).astype(np.str_),
        cycle=cat([b.cycle for b in batches]),
        sync_index=cat([b.sync_index for b in batches]),
        kind=cat([b.kind for b in batches]),
        setpoint_rad=cat([b.setpoint_rad for b in batches]).reshape(-1, 5),
        measured_rad=cat([b.measured_rad for b in batches]).reshape(-1, 5),
        measured_qd_rad_s=cat([b.measured_qd_rad_s for b in batches]).reshape(-1, 5),
        pivot_error_mm=cat([b.pivot_error_mm for b in batches]),
        clearance_mm=cat([b.clearance_mm for b in batches]),
        lateness_s=cat([b.lateness_s for b in batches]),
        severity=cat([b.severity for b in batches]),
        dropped=sum(b.dropped for b in batches),
        torn=sum(b.torn for b in batches),
    )
