"""The durable journal: the service's record of truth (FIELD-NOTES "rerun-sdk 0.41": a safety
record needs its own durable journal; the rerun recording is best-effort telemetry).

Format: append-only JSON Lines, one record per line, ASCII only::

    {"seq": 0, "t_wall_s": 1765584000.123, "t_mono_s": 5321.004, "type": "startup", ...}

``seq`` counts from 0 and is contiguous within one journal file; ``t_wall_s`` is seconds since
the Unix epoch (UTC), ``t_mono_s`` seconds on the host's monotonic clock (meaningful only
within one boot); ``type`` matches ``[a-z_]+`` (the types the service writes, and their
fields, are listed in :data:`SERVICE_TYPES` and under "Operation records" below); the
payload's keys follow at the top level and may not reuse those four names.

Durability: each record is serialised in full (``allow_nan=False``: NaN and infinities are
rejected before anything is written), then written with ``os.write`` of the whole line to a
descriptor opened ``O_APPEND``, then ``os.fsync``'d (policy ``"always"``, the default;
``"never"`` is for tests and benchmarks). A record is in the journal once ``append``
returns, and only then.

Storage failures never leave a torn line in the middle (issue 9, finding 7). The writer
knows the offset of the end of its last whole record. When a write or its fsync fails (a
full disk: ``ENOSPC`` after a short write; an I/O error: ``EIO`` from fsync), it truncates
the file back to that offset and raises :class:`JournalUnavailable`, naming the path, the
record type and the OS error: the record is not in the journal, and the file ends at its
last whole record. If even the truncation fails, the next ``append`` retries it before it
writes anything, and raises again while it cannot. Once a write succeeds again (space
freed), a ``journal_unavailable`` record that names what was lost goes just before that
record, in the same write (:meth:`Journal.append`), so the gap is itself on the record.

A torn last line found on open (a power cut between a write and its truncation; or a journal
from before this rule) is cut off and replaced by a ``journal_repair`` record that keeps its
bytes as evidence (``removed_text``, ``removed_bytes``, ``offset``); if that record cannot be
written, the file is restored to what it was and the open fails with
:class:`JournalUnavailable`. A last line that lacks only its newline is a whole record and
gets its newline.

One writer per file: :class:`Journal` takes an exclusive ``flock`` on the file and a second
writer (in this process or another) gets :class:`JournalError`. The kernel drops the lock
when the writer dies, so a restart after ``kill -9`` opens the file again. Readers
(:func:`read_journal`, ``saroa journal``) take no lock.

Operation records (the fields the service writes; readers accept missing optional ones):

* ``operation_start``: ``operation_id``, ``kind`` (``"plan"`` or ``"realign"``), ``plan_id``,
  ``duration_s``, ``recording`` (the recording's path, or null when recording is off).
* ``operation_progress`` (optional, at the service's own pace), ``operation_paused``,
  ``operation_resumed``: ``operation_id`` and ``progress`` (0..1, the fraction of the
  trajectory's time done) where known; ``reason``.
* ``operation_result``: ``operation_id``, ``kind``, ``result`` (``succeeded``,
  ``cancelled``, ``stopped_by_safety``, ``failed``; ``rejected`` for an execution refused
  before it started, which has no ``operation_id``), ``reason``, and ``recording``: see
  :func:`recording_status` (a recording failure is named there, with its reason).
* ``recording_failed``: ``operation_id``, ``path``, ``reason``: a recording write or close
  failed (the rerun file is truncated or missing); the operation goes on.
* ``operation_interrupted``: written by the restarted service for every operation that
  started without a result (:func:`interrupted_operations`,
  :meth:`InterruptedOperation.record_payload`).
* ``journal_unavailable``: see above (``lost_records``, ``lost_types``, ``first_failure``,
  ``last_failure``). ``journal_repair``: see above.

:func:`operations` lists every operation of a scan with its start, end, result and reason
(``saroa journal``).
"""

from __future__ import annotations

import contextlib
import datetime
import enum
import errno
import fcntl
import json
import math
import os
import re
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

import numpy as np

RESERVED_KEYS = ("seq", "t_wall_s", "t_mono_s", "type")
"""Header keys of every record, in the order they are written; payloads may not use them."""

TYPE_PATTERN = re.compile(r"[a-z_]+")
"""What a record ``type`` must match (in full)."""

SERVICE_TYPES = (
    "startup",
    "shutdown",
    "request",
    "state_transition",
    "safety_event",
    "estop",
    "realign",
    "operation_start",
    "operation_progress",
    "operation_paused",
    "operation_resumed",
    "operation_result",
    "operation_interrupted",
    "recording_failed",
    "journal_unavailable",
    "journal_repair",
)
"""The record types the service writes (any type matching :data:`TYPE_PATTERN` is accepted)."""

LOST_TYPES_MAX = 32
"""Distinct record types counted by name in a ``journal_unavailable`` record (more are
counted under ``"..."``)."""

EXCERPT_CHARS = 200
"""Characters of a bad or torn line kept in :class:`BadLine` and ``journal_repair``."""


class JournalError(Exception):
    """The journal cannot do what was asked: bad record, locked file or I/O failure.

    A rejected record (bad type, reserved key, NaN, unserialisable value) changes nothing in
    the file. A storage failure is the subclass :class:`JournalUnavailable`.
    """


class JournalUnavailable(JournalError):
    """A record could not be stored (disk full, I/O error): it is not in the journal.

    ``path``: the journal file. ``record_type``: the record that was not written.
    ``os_error``: the :class:`OSError` from ``write``, ``fsync`` or ``ftruncate``.
    ``rolled_back``: True when the file ends at its last whole record (the partial write was
    truncated away); False when the truncation failed too (the next ``append`` retries it
    before writing, and nothing is ever appended after a torn line). ``str(exc)`` is one line,
    for the service's FAULT reason (``"journal unavailable: " + str(exc)``)::

        /data/journal/saroa.jsonl: operation_result record not written: No space left on
        device (errno 28, ENOSPC); the file ends at its last whole record
    """

    def __init__(
        self, path: Path, record_type: str, os_error: OSError, *, rolled_back: bool
    ) -> None:
        self.path = path
        self.record_type = record_type
        self.os_error = os_error
        self.rolled_back = rolled_back
        code = os_error.errno
        name = errno.errorcode.get(code, "?") if code is not None else "?"
        what = os_error.strerror or str(os_error) or type(os_error).__name__
        tail = (
            "the file ends at its last whole record"
            if rolled_back
            else "its partial line could not be truncated yet (retried before the next write)"
        )
        super().__init__(
            f"{path}: {record_type} record not written: {what} (errno {code}, {name}); {tail}"
        )


class FsyncPolicy(enum.Enum):
    """When to ``os.fsync`` the journal."""

    ALWAYS = "always"
    """After every record (the default: a record is durable once ``append`` returns)."""
    NEVER = "never"
    """Never (tests of speed): records survive a process kill, not a power cut."""


@dataclass(frozen=True)
class BadLine:
    """A line of the journal that is not a valid record.

    ``line_no`` counts from 1; ``reason`` says what is wrong; ``text`` is the start of the line
    (at most :data:`EXCERPT_CHARS` characters, undecodable bytes replaced).
    """

    line_no: int
    reason: str
    text: str


@dataclass(frozen=True)
class JournalScan:
    """What a journal file holds.

    ``records``: the valid records in file order (dicts with the header keys first).
    ``torn_tail``: the file did not end with a newline (a writer died mid-line); the torn
    line is in ``bad_lines`` unless it happens to be a complete record, in which case it is
    in ``records``. ``bad_lines``: every line that is not a valid record. ``size_bytes``: the
    file's size when scanned. ``torn_tail_offset``: with a torn tail, the byte offset where
    that last line starts (else None); ``torn_tail_is_record``: that line is a whole record
    that lacks only its newline.
    """

    records: tuple[dict[str, Any], ...]
    torn_tail: bool
    bad_lines: tuple[BadLine, ...]
    size_bytes: int = 0
    torn_tail_offset: int | None = None
    torn_tail_is_record: bool = False

    @property
    def next_seq(self) -> int:
        """The sequence number the next record gets: one past the largest seen, else 0."""
        return max((int(r["seq"]) for r in self.records), default=-1) + 1

    @property
    def seq_contiguous(self) -> bool:
        """True when the records' ``seq`` run 0, 1, 2, ... without gaps or repeats."""
        return all(int(r["seq"]) == i for i, r in enumerate(self.records))

    @property
    def ok(self) -> bool:
        """No torn tail, no bad lines, contiguous sequence."""
        return not self.torn_tail and not self.bad_lines and self.seq_contiguous


def _json_default(o: object) -> object:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, enum.Enum):
        return o.value
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


def _find_non_finite(obj: object, where: str) -> str | None:
    """Path of the first NaN/inf inside ``obj`` (after numpy conversion), or None."""
    if isinstance(obj, np.ndarray | np.generic):
        obj = obj.tolist()
    if isinstance(obj, float):
        return None if math.isfinite(obj) else f"{where} = {obj!r}"
    if isinstance(obj, Mapping):
        for k, v in obj.items():
            found = _find_non_finite(v, f"{where}[{k!r}]")
            if found:
                return found
    elif isinstance(obj, list | tuple):
        for i, v in enumerate(obj):
            found = _find_non_finite(v, f"{where}[{i}]")
            if found:
                return found
    return None


def encode_record(record: Mapping[str, Any]) -> bytes:
    """One record as its journal line (ASCII JSON, compact, ending in ``\\n``).

    numpy arrays and scalars, enums (their value) and paths (``str``) are converted. Raises
    :class:`JournalError` naming the offending value for NaN/inf or unserialisable values.
    """
    try:
        text = json.dumps(record, allow_nan=False, separators=(",", ":"), default=_json_default)
    except ValueError as exc:
        where = _find_non_finite(dict(record), "record")
        if where is None:  # e.g. a circular reference
            raise JournalError(
                f"journal record type {record.get('type')!r}: {exc}; nothing written"
            ) from exc
        raise JournalError(
            f"journal record type {record.get('type')!r}: {where} is not JSON "
            f"(NaN and infinities are not allowed); nothing written"
        ) from exc
    except (TypeError, RecursionError) as exc:
        raise JournalError(
            f"journal record type {record.get('type')!r}: {exc}; nothing written"
        ) from exc
    return (text + "\n").encode("ascii")


def _validate_record(obj: object) -> str | None:
    """Why ``obj`` (a decoded line) is not a record, or None."""
    if not isinstance(obj, dict):
        return f"not a JSON object ({type(obj).__name__})"
    seq = obj.get("seq")
    if not isinstance(seq, int) or isinstance(seq, bool) or seq < 0:
        return f"seq = {seq!r}: expected an integer >= 0"
    for key in ("t_wall_s", "t_mono_s"):
        v = obj.get(key)
        if not isinstance(v, int | float) or isinstance(v, bool):
            return f"{key} = {v!r}: expected a number of seconds"
    kind = obj.get("type")
    if not isinstance(kind, str) or not TYPE_PATTERN.fullmatch(kind):
        return f"type = {kind!r}: expected a string matching [a-z_]+"
    return None


def _parse_constant(name: str) -> float:
    raise ValueError(f"{name} is not JSON")


def scan_bytes(data: bytes) -> JournalScan:
    """Parse a journal's bytes (see :func:`read_journal`). Never raises on content."""
    records: list[dict[str, Any]] = []
    bad: list[BadLine] = []
    lines = data.split(b"\n")
    torn = lines[-1] != b""
    if not torn:
        lines.pop()  # the empty string after the final newline
    tail_is_record = False
    for i, raw in enumerate(lines, start=1):
        excerpt = raw[:EXCERPT_CHARS].decode("utf-8", errors="replace")
        is_tail = torn and i == len(lines)
        try:
            obj = json.loads(raw.decode("ascii"), parse_constant=_parse_constant)
        except (UnicodeDecodeError, ValueError, RecursionError) as exc:
            what = "torn last line (no newline)" if is_tail else "not JSON"
            bad.append(BadLine(i, f"{what}: {exc}", excerpt))
            continue
        reason = _validate_record(obj)
        if reason is not None:
            what = "torn last line (no newline): " if is_tail else ""
            bad.append(BadLine(i, what + reason, excerpt))
            continue
        records.append(obj)
        tail_is_record = is_tail
    offset = data.rfind(b"\n") + 1 if torn else None
    return JournalScan(tuple(records), torn, tuple(bad), len(data), offset, tail_is_record)


def read_journal(path: str | os.PathLike[str]) -> JournalScan:
    """Scan a journal file without changing it.

    A missing file is an empty journal. Raises :class:`JournalError` if the file exists but
    cannot be read.
    """
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        return JournalScan((), False, (), 0)
    except OSError as exc:
        raise JournalError(f"journal {p}: cannot read ({exc})") from exc
    return scan_bytes(data)


class Journal:
    """An open journal file: the one writer of ``path``. Thread-safe.

    ``fsync``: :class:`FsyncPolicy` or its value (``"always"``, ``"never"``).
    ``wall_clock_s`` / ``mono_clock_s``: the clocks stamped on each record (seconds; inject
    fakes in tests). On open the file is created if needed (mode 0o644, its directory
    fsync'd), locked, scanned (:attr:`scan`: what was found, before any repair), and a torn
    tail is repaired (:attr:`repair`: the ``journal_repair`` record written, or None; see
    the module's docstring). Raises :class:`JournalError` if the file is locked by another
    writer or cannot be opened, :class:`JournalUnavailable` if a needed repair cannot be
    written. Use as a context manager or call :meth:`close` (idempotent).

    After a failed append, :attr:`last_failure` holds the :class:`JournalUnavailable` until
    an append succeeds again.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        fsync: FsyncPolicy | str = FsyncPolicy.ALWAYS,
        wall_clock_s: Callable[[], float] = time.time,
        mono_clock_s: Callable[[], float] = time.monotonic,
    ) -> None:
        try:
            self.fsync_policy = FsyncPolicy(fsync)
        except ValueError:
            raise JournalError(
                f"fsync policy {fsync!r}: expected one of "
                + ", ".join(p.value for p in FsyncPolicy)
            ) from None
        self.path = Path(path)
        self._wall = wall_clock_s
        self._mono = mono_clock_s
        self._lock = threading.Lock()
        self._fd = -1
        self._size = 0
        """Where the last whole record ends (bytes): a failed write is truncated back here."""
        self._tail_dirty = False
        """A failed write could not be truncated away: retry before the next write."""
        self._lost: list[tuple[float, str, str]] = []
        """(t_wall_s, record type, error) of the appends that failed since the last success
        (the first :data:`LOST_TYPES_MAX` kept in full; all counted in ``_lost_count``)."""
        self._lost_count = 0
        self._lost_types: dict[str, int] = {}
        self.last_failure: JournalUnavailable | None = None
        self.repair: dict[str, Any] | None = None
        created = not self.path.exists()
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_APPEND | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as exc:
            raise JournalError(f"journal {self.path}: cannot open for append ({exc})") from exc
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            raise JournalError(
                f"journal {self.path}: locked by another writer ({exc.strerror})"
            ) from exc
        self._fd = fd
        try:
            if created:
                self._fsync_dir()
            self.scan = self._read_locked()
            self._size = self.scan.size_bytes
            self._next_seq = self.scan.next_seq
            if self.scan.torn_tail:
                self._repair_tail(self.scan)
        except BaseException:
            self.close()
            raise

    def _read_locked(self) -> JournalScan:
        """Scan the file through the locked descriptor (what this writer will append to)."""
        chunks: list[bytes] = []
        try:
            size, done = os.fstat(self._fd).st_size, 0
            while done < size:  # one pread returns at most ~2 GiB
                chunk = os.pread(self._fd, size - done, done)
                if not chunk:
                    break
                chunks.append(chunk)
                done += len(chunk)
        except OSError as exc:
            raise JournalError(f"journal {self.path}: cannot read ({exc})") from exc
        return scan_bytes(b"".join(chunks))

    def _repair_tail(self, scan: JournalScan) -> None:
        """End a torn last line: a whole record gets its newline; a partial one is cut off and
        replaced by a ``journal_repair`` record that keeps its bytes (or nothing changes and
        :class:`JournalUnavailable` is raised)."""
        if scan.torn_tail_is_record:
            self._write_at_end(b"\n", "journal_repair")
            return
        offset = scan.torn_tail_offset
        assert offset is not None
        try:
            removed = os.pread(self._fd, scan.size_bytes - offset, offset)
        except OSError as exc:
            raise JournalError(f"journal {self.path}: cannot read its torn tail ({exc})") from exc
        payload = {
            "reason": "a torn last line (a write that did not complete: disk full, I/O error, "
            "power loss or kill) was cut off; its bytes are kept here",
            "offset": offset,
            "removed_bytes": len(removed),
            "removed_text": removed[:EXCERPT_CHARS].decode("utf-8", errors="replace"),
        }
        record = self._stamp("journal_repair", payload)
        line = encode_record(record)
        try:
            os.ftruncate(self._fd, offset)
        except OSError as exc:
            raise JournalUnavailable(self.path, "journal_repair", exc, rolled_back=False) from exc
        self._size = offset
        try:
            self._write_at_end(line, "journal_repair")
        except JournalUnavailable:
            # nothing may be lost by opening: put the torn bytes back as they were
            with contextlib.suppress(OSError):
                os.write(self._fd, removed)
            raise
        self._next_seq += 1
        self.repair = json.loads(line)

    # ------------------------------------------------------------------ writing
    def append(self, record_type: str, payload: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """Write one record durably (per the fsync policy) and return it.

        ``record_type`` must match ``[a-z_]+``; ``payload`` maps string keys (not ``seq``,
        ``t_wall_s``, ``t_mono_s``, ``type``) to JSON-serialisable values (numpy arrays and
        scalars, enums and paths are converted; NaN/inf are rejected). A rejected record
        raises :class:`JournalError` and writes nothing. A storage failure raises
        :class:`JournalUnavailable`: the record is not in the journal, no sequence number is
        consumed, and the file ends at its last whole record. The first append that succeeds
        after failures writes a ``journal_unavailable`` record just before it, in the same
        write (both or neither; ``lost_records``: how
        many appends failed; ``lost_types``: how many of each type; ``first_failure`` and
        ``last_failure``: ``{"t_wall_s", "record_type", "error"}``), so the returned record's
        ``seq`` is then one past that one's.
        """
        if not isinstance(record_type, str) or not TYPE_PATTERN.fullmatch(record_type):
            raise JournalError(
                f"journal record type {record_type!r}: expected a string matching [a-z_]+"
            )
        body = dict(payload or {})
        clash = [k for k in RESERVED_KEYS if k in body]
        if clash:
            raise JournalError(
                f"journal record type {record_type!r}: payload key(s) {', '.join(clash)} "
                f"are reserved for the header"
            )
        bad_keys = [k for k in body if not isinstance(k, str)]
        if bad_keys:
            raise JournalError(
                f"journal record type {record_type!r}: payload keys must be strings, "
                f"got {bad_keys[0]!r}"
            )
        with self._lock:
            if self._fd < 0:
                raise JournalError(f"journal {self.path}: closed")
            line = encode_record(self._stamp(record_type, body))  # rejects before any I/O
            gap = b""
            if self._lost_count:  # the gap and the record go in one write: both or neither
                gap = encode_record(self._stamp("journal_unavailable", self._gap_payload()))
                self._next_seq += 1
                line = encode_record(self._stamp(record_type, body))
                self._next_seq -= 1
            try:
                self._write_at_end(gap + line, record_type)
            except JournalUnavailable as exc:
                self._note_lost(record_type, exc)
                raise
            if gap:
                self._next_seq += 1
                self._lost.clear()
                self._lost_types.clear()
                self._lost_count = 0
            self._next_seq += 1
            self.last_failure = None
        return json.loads(line)  # type: ignore[no-any-return]

    def _stamp(self, record_type: str, body: Mapping[str, Any]) -> dict[str, Any]:
        return {
            "seq": self._next_seq,
            "t_wall_s": float(self._wall()),
            "t_mono_s": float(self._mono()),
            "type": record_type,
            **body,
        }

    def _gap_payload(self) -> dict[str, Any]:
        def failure(f: tuple[float, str, str]) -> dict[str, Any]:
            return {"t_wall_s": f[0], "record_type": f[1], "error": f[2]}

        return {
            "reason": f"{self._lost_count} record(s) could not be stored and are missing "
            "before this one",
            "lost_records": self._lost_count,
            "lost_types": dict(self._lost_types),
            "first_failure": failure(self._lost[0]),
            "last_failure": failure(self._lost[-1]),
        }

    def _note_lost(self, record_type: str, exc: JournalUnavailable) -> None:
        self.last_failure = exc
        self._lost_count += 1
        if record_type in self._lost_types or len(self._lost_types) < LOST_TYPES_MAX:
            self._lost_types[record_type] = self._lost_types.get(record_type, 0) + 1
        else:
            self._lost_types["..."] = self._lost_types.get("...", 0) + 1
        entry = (float(self._wall()), record_type, str(exc))
        if len(self._lost) < 2:
            self._lost.append(entry)
        else:
            self._lost[-1] = entry  # the first and the latest are what the record names

    def _write_at_end(self, data: bytes, record_type: str) -> None:
        """Append ``data`` at :attr:`_size` and fsync it (per the policy), or leave the file
        ending at :attr:`_size` and raise :class:`JournalUnavailable`."""
        if self._tail_dirty:  # an earlier failure could not be truncated away: first that
            try:
                self._truncate_to(self._size)
            except OSError as exc:
                raise JournalUnavailable(self.path, record_type, exc, rolled_back=False) from exc
        view = memoryview(data)
        try:
            while view:
                n = os.write(self._fd, view)  # O_APPEND: at the end, which is _size
                view = view[n:]
            if self.fsync_policy is FsyncPolicy.ALWAYS:
                os.fsync(self._fd)
        except OSError as exc:
            try:
                self._truncate_to(self._size)
                rolled_back = True
            except OSError:
                rolled_back = False
            raise JournalUnavailable(self.path, record_type, exc, rolled_back=rolled_back) from exc
        self._size += len(data)

    def _truncate_to(self, size: int) -> None:
        """Cut the file back to ``size`` bytes (and fsync that); marks the tail dirty until it
        succeeds."""
        self._tail_dirty = True
        os.ftruncate(self._fd, size)
        if self.fsync_policy is FsyncPolicy.ALWAYS:
            with contextlib.suppress(OSError):  # the data is gone from the file either way
                os.fsync(self._fd)
        self._tail_dirty = False

    def _fsync_dir(self) -> None:
        if self.fsync_policy is FsyncPolicy.NEVER:
            return
        dfd = os.open(self.path.parent, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)

    # ------------------------------------------------------------------ state
    @property
    def next_seq(self) -> int:
        """The sequence number the next record will get."""
        with self._lock:
            return self._next_seq

    @property
    def size_bytes(self) -> int:
        """Where the last whole record ends: the file's length when no write is failing."""
        with self._lock:
            return self._size

    @property
    def closed(self) -> bool:
        """True after :meth:`close`."""
        return self._fd < 0

    def close(self) -> None:
        """Release the lock and close the file (idempotent). Records are already durable."""
        with self._lock:
            if self._fd >= 0:
                fd, self._fd = self._fd, -1
                os.close(fd)  # closing drops the flock

    def __enter__(self) -> Journal:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __del__(self) -> None:
        if getattr(self, "_fd", -1) >= 0:
            os.close(self._fd)
            self._fd = -1


# ---------------------------------------------------------------------- operations (pure)

OPERATION_END_TYPES = ("operation_result", "operation_interrupted")
"""Record types that close an operation."""

PROGRESS_TYPES = ("operation_progress", "operation_paused", "operation_resumed")
"""Record types whose ``progress`` field (0..1) is an operation's progress."""


def recording_status(
    path: str | os.PathLike[str] | None,
    *,
    enabled: bool,
    errors: Sequence[str] = (),
) -> dict[str, Any]:
    """The ``recording`` field of an ``operation_result`` record (and of the final update).

    ``{"path": str | None, "status": "complete" | "failed" | "off", "reason": str}``: ``off``
    when recording is disabled; ``failed`` when the recorder could not create its file
    (``path`` None) or reported errors (``errors``: its messages, first ones first: a full
    disk truncates a rerun file), with the first error as the reason; else ``complete``.
    """
    where = str(path) if path is not None else None
    if not enabled:
        return {"path": where, "status": "off", "reason": "recording is disabled"}
    if where is None:
        why = errors[0] if errors else "the recording file could not be created"
        return {"path": None, "status": "failed", "reason": f"no recording: {why}"}
    if errors:
        more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
        return {
            "path": where,
            "status": "failed",
            "reason": f"recording incomplete: {errors[0]}{more}",
        }
    return {"path": where, "status": "complete", "reason": "recorded"}


def _recording_path(value: object) -> str | None:
    """An ``operation_start``'s or ``operation_result``'s ``recording`` as a path."""
    if isinstance(value, str):
        return value
    if isinstance(value, Mapping) and isinstance(value.get("path"), str):
        return str(value["path"])
    return None


def _progress(value: object) -> float | None:
    if isinstance(value, int | float) and not isinstance(value, bool) and 0 <= value <= 1:
        return float(value)
    return None


@dataclass(frozen=True)
class InterruptedOperation:
    """An operation that started and has neither a result nor an interruption record.

    ``operation_id``, ``kind`` and ``plan_id``: from its ``operation_start`` (seq
    ``start_seq``, at ``start_t_wall_s``). ``last_progress``: the latest ``progress`` (0..1)
    the journal holds for it (``operation_progress``, ``operation_paused``,
    ``operation_resumed``), with the seq of that record, or None. ``last_record_type`` /
    ``last_seq``: the latest record that names it (``operation_paused`` means it was paused
    when the service died). ``recording``: the path its ``operation_start`` names, or None
    (a recording cut by ``kill -9`` lacks its last ~0.2 s: FIELD-NOTES "rerun-sdk 0.41").
    """

    operation_id: str
    kind: str | None
    plan_id: str | None
    start_seq: int
    start_t_wall_s: float
    last_progress: float | None
    last_progress_seq: int | None
    last_record_type: str
    last_seq: int
    recording: str | None

    def record_payload(self, reason: str | None = None) -> dict[str, Any]:
        """The payload of its ``operation_interrupted`` record:
        ``journal.append("operation_interrupted", op.record_payload())``. ``reason``
        defaults to one that names its start and its last progress."""
        if reason is None:
            at = (
                f"last progress {self.last_progress:.0%} (seq {self.last_progress_seq})"
                if self.last_progress is not None
                else "no progress on record"
            )
            reason = (
                f"the service stopped while it ran (kill, crash or power loss) and has "
                f"restarted: started at seq {self.start_seq}, {at}, last record "
                f"{self.last_record_type} (seq {self.last_seq}); the arm's state after it is "
                f"the restarted service's measured state"
            )
        return {
            "operation_id": self.operation_id,
            "kind": self.kind,
            "plan_id": self.plan_id,
            "result": "interrupted",
            "reason": reason,
            "start_seq": self.start_seq,
            "start_t_wall_s": self.start_t_wall_s,
            "last_progress": self.last_progress,
            "last_progress_seq": self.last_progress_seq,
            "last_record_type": self.last_record_type,
            "last_seq": self.last_seq,
            "recording": self.recording,
        }


@dataclass
class _OpTrace:
    start: dict[str, Any]
    end: dict[str, Any] | None = None
    last: dict[str, Any] | None = None
    progress: tuple[float, int] | None = None
    restarted_after: dict[str, Any] | None = None
    """The first ``startup`` after its start while it had no end (the service restarted)."""


def _trace(scan: JournalScan) -> dict[str, _OpTrace]:
    """Every operation of ``scan`` by id, in start order."""
    ops: dict[str, _OpTrace] = {}
    for rec in scan.records:
        kind = rec["type"]
        if kind == "startup":
            for open_op in ops.values():
                if open_op.end is None and open_op.restarted_after is None:
                    open_op.restarted_after = rec
            continue
        op_id = rec.get("operation_id")
        if not isinstance(op_id, str):
            continue
        if kind == "operation_start":
            if op_id not in ops:  # a repeated start (a bug elsewhere) keeps the first
                ops[op_id] = _OpTrace(rec, last=rec)
            continue
        t = ops.get(op_id)
        if t is None:
            continue  # a record about an operation whose start is not in this file
        t.last = rec
        if kind in OPERATION_END_TYPES and t.end is None:
            t.end = rec
        p = _progress(rec.get("progress"))
        if p is not None and t.end is None:
            t.progress = (p, int(rec["seq"]))
    return ops


def _str_or_none(value: object) -> str | None:
    return value if isinstance(value, str) else None


def interrupted_operations(scan: JournalScan) -> list[InterruptedOperation]:
    """The operations in ``scan`` that started and never got an ``operation_result`` or an
    ``operation_interrupted``, in start order. Pure.

    Call it at start-up, on :attr:`Journal.scan` and before this process starts any
    operation (every open operation then belongs to a process that is gone), and append one
    ``operation_interrupted`` record for each (:meth:`InterruptedOperation.record_payload`).
    """
    out: list[InterruptedOperation] = []
    for op_id, t in _trace(scan).items():
        if t.end is not None:
            continue
        last = t.last or t.start
        out.append(
            InterruptedOperation(
                operation_id=op_id,
                kind=_str_or_none(t.start.get("kind")),
                plan_id=_str_or_none(t.start.get("plan_id")),
                start_seq=int(t.start["seq"]),
                start_t_wall_s=float(t.start["t_wall_s"]),
                last_progress=t.progress[0] if t.progress else None,
                last_progress_seq=t.progress[1] if t.progress else None,
                last_record_type=str(last["type"]),
                last_seq=int(last["seq"]),
                recording=_recording_path(t.start.get("recording")),
            )
        )
    return out


OperationStatus = Literal["finished", "interrupted", "open"]


@dataclass(frozen=True)
class OperationEntry:
    """One operation as ``saroa journal`` lists it.

    ``status``: ``finished`` (an ``operation_result``), ``interrupted`` (an
    ``operation_interrupted``, or a ``startup`` after its start with no result: the service
    restarted without recording it), ``open`` (neither: it is running, or the service died
    and has not restarted). ``result``: the result's ``result`` (``succeeded``, ...),
    ``"interrupted"``, or None while open. ``end_t_wall_s``: the time of the closing record
    (for an unrecorded interruption, of the restart), or None.
    """

    operation_id: str
    kind: str | None
    plan_id: str | None
    status: OperationStatus
    start_t_wall_s: float
    end_t_wall_s: float | None
    result: str | None
    reason: str
    last_progress: float | None
    recording: str | None
    recording_status: str | None
    start_seq: int
    end_seq: int | None

    def to_json(self) -> dict[str, Any]:
        """The entry as ``saroa journal --json`` prints it (times also as ISO 8601 UTC)."""
        return {
            "operation_id": self.operation_id,
            "kind": self.kind,
            "plan_id": self.plan_id,
            "status": self.status,
            "start": _iso_utc(self.start_t_wall_s),
            "end": _iso_utc(self.end_t_wall_s) if self.end_t_wall_s is not None else None,
            "result": self.result,
            "reason": self.reason,
            "start_t_wall_s": self.start_t_wall_s,
            "end_t_wall_s": self.end_t_wall_s,
            "last_progress": self.last_progress,
            "recording": self.recording,
            "recording_status": self.recording_status,
            "start_seq": self.start_seq,
            "end_seq": self.end_seq,
        }


def _iso_utc(t_wall_s: float) -> str:
    """``2025-12-13T00:00:00.123Z``."""
    when = datetime.datetime.fromtimestamp(t_wall_s, tz=datetime.UTC)
    return when.strftime("%Y-%m-%dT%H:%M:%S.") + f"{when.microsecond // 1000:03d}Z"


def operations(scan: JournalScan) -> list[OperationEntry]:
    """Every operation of ``scan`` (one with an ``operation_start``), in start order. Pure."""
    out: list[OperationEntry] = []
    for op_id, t in _trace(scan).items():
        start, end = t.start, t.end
        recording = _recording_path(start.get("recording"))
        rec_status: str | None = None
        last_progress = t.progress[0] if t.progress else None
        if end is not None and end["type"] == "operation_result":
            status: OperationStatus = "finished"
            result = _str_or_none(end.get("result")) or "unknown"
            reason = _str_or_none(end.get("reason")) or ""
            rec_field = end.get("recording")
            recording = _recording_path(rec_field) or recording
            if isinstance(rec_field, Mapping):
                rec_status = _str_or_none(rec_field.get("status"))
        elif end is not None:
            status, result = "interrupted", "interrupted"
            reason = _str_or_none(end.get("reason")) or "interrupted"
            last_progress = _progress(end.get("last_progress"))
        elif t.restarted_after is not None:
            status, result, end = "interrupted", "interrupted", t.restarted_after
            reason = (
                f"no result: the service restarted (startup at seq {end['seq']}) without "
                "recording this operation's end"
            )
        else:
            status, result = "open", None
            reason = "no result yet: running, or the service stopped and has not restarted"
        out.append(
            OperationEntry(
                operation_id=op_id,
                kind=_str_or_none(start.get("kind")),
                plan_id=_str_or_none(start.get("plan_id")),
                status=status,
                start_t_wall_s=float(start["t_wall_s"]),
                end_t_wall_s=float(end["t_wall_s"]) if end is not None else None,
                result=result,
                reason=reason,
                last_progress=last_progress,
                recording=recording,
                recording_status=rec_status,
                start_seq=int(start["seq"]),
                end_seq=int(end["seq"]) if end is not None else None,
            )
        )
    return out


@dataclass(frozen=True)
class JournalReport:
    """What ``saroa journal`` prints: a journal's operations and its health."""

    path: Path
    scan: JournalScan
    entries: tuple[OperationEntry, ...]

    def to_json(self) -> dict[str, Any]:
        """``saroa journal --json``: one object with an ``operations`` list."""
        return {
            "journal": str(self.path),
            "records": len(self.scan.records),
            "size_bytes": self.scan.size_bytes,
            "torn_tail": self.scan.torn_tail,
            "seq_contiguous": self.scan.seq_contiguous,
            "bad_lines": [
                {"line_no": b.line_no, "reason": b.reason, "text": b.text}
                for b in self.scan.bad_lines
            ],
            "operations": [e.to_json() for e in self.entries],
        }

    def lines(self) -> list[str]:
        """The report for people: a summary line, warnings, then one row per operation."""
        n_int = sum(e.status == "interrupted" for e in self.entries)
        n_open = sum(e.status == "open" for e in self.entries)
        out = [
            f"{self.path}: {len(self.scan.records)} records, {len(self.entries)} operations "
            f"({n_int} interrupted, {n_open} open)"
        ]
        if self.scan.bad_lines:
            n = len(self.scan.bad_lines)
            first = self.scan.bad_lines[0]
            out.append(
                f"warning: {n} bad line{'s' if n > 1 else ''} (first: line {first.line_no}: "
                f"{first.reason})"
            )
        if not self.scan.seq_contiguous:
            out.append("warning: the records' seq are not contiguous (records missing)")
        if not self.entries:
            return out
        rows = [
            (
                e.operation_id,
                e.kind or "-",
                _people_time(e.start_t_wall_s),
                _people_time(e.end_t_wall_s) if e.end_t_wall_s is not None else "-",
                (e.result or "(open)")
                + (
                    f" at {e.last_progress:.0%}"
                    if e.status != "finished" and e.last_progress is not None
                    else ""
                ),
                e.reason + (f" [recording {e.recording_status}]" if e.recording_status else ""),
            )
            for e in self.entries
        ]
        head = ("operation", "kind", "start (UTC)", "end (UTC)", "result", "reason")
        widths = [max(len(r[i]) for r in (head, *rows)) for i in range(5)]
        for r in (head, *rows):
            out.append(
                "  ".join(c.ljust(w) for c, w in zip(r[:5], widths, strict=True)) + "  " + r[5]
            )
        return out


def _people_time(t_wall_s: float) -> str:
    """``2025-12-13 00:00:02.000`` (UTC)."""
    return _iso_utc(t_wall_s).replace("T", " ").rstrip("Z")


def journal_report(path: str | os.PathLike[str]) -> JournalReport:
    """Read a journal (no lock: the service may be writing it) and list its operations.
    Raises :class:`JournalError` if the file does not exist or cannot be read."""
    p = Path(path)
    if not p.exists():
        raise JournalError(f"journal {p} does not exist")
    scan = read_journal(p)
    return JournalReport(p, scan, tuple(operations(scan)))
