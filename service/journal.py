"""The durable journal: the service's record of truth (FIELD-NOTES "rerun-sdk 0.41": a safety
record needs its own durable journal; the rerun recording is best-effort telemetry).

Format: append-only JSON Lines, one record per line, ASCII only::

    {"seq": 0, "t_wall_s": 1765584000.123, "t_mono_s": 5321.004, "type": "startup", ...}

``seq`` counts from 0 and is contiguous within one journal file; ``t_wall_s`` is seconds since
the Unix epoch (UTC), ``t_mono_s`` seconds on the host's monotonic clock (meaningful only
within one boot); ``type`` matches ``[a-z_]+`` (the service uses ``request``,
``state_transition``, ``safety_event``, ``operation_result``, ``startup``, ``shutdown``); the
payload's keys follow at the top level and may not reuse those four names.

Durability: each record is serialised in full (``allow_nan=False``: NaN and infinities are
rejected before anything is written), then written with one ``os.write`` of the whole line
to a descriptor opened ``O_APPEND``, then ``os.fsync``'d (policy ``"always"``, the default;
``"never"`` is for tests and benchmarks). A ``kill -9`` can therefore leave at most one
partial last line. Opening a journal scans it, continues the sequence, and if the last line
is torn ends it with a newline, so the next record starts on a fresh line and every complete
line stays parseable. The torn line is kept (append-only: evidence is never truncated) and is
reported by :func:`read_journal` as a bad line.

One writer per file: :class:`Journal` takes an exclusive ``flock`` on the file and a second
writer (in this process or another) gets :class:`JournalError`. The kernel drops the lock
when the writer dies, so a restart after ``kill -9`` opens the file again.
"""

from __future__ import annotations

import enum
import fcntl
import json
import math
import os
import re
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

RESERVED_KEYS = ("seq", "t_wall_s", "t_mono_s", "type")
"""Header keys of every record, in the order they are written; payloads may not use them."""

TYPE_PATTERN = re.compile(r"[a-z_]+")
"""What a record ``type`` must match (in full)."""

SERVICE_TYPES = (
    "request",
    "state_transition",
    "safety_event",
    "operation_result",
    "startup",
    "shutdown",
)
"""The record types the service writes (any type matching :data:`TYPE_PATTERN` is accepted)."""


class JournalError(Exception):
    """The journal cannot do what was asked: bad record, locked file or I/O failure.

    A rejected record (bad type, reserved key, NaN, unserialisable value) changes nothing in
    the file. An I/O failure while writing may leave a partial line; the next append then
    starts on a fresh line.
    """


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
    (at most 200 characters, undecodable bytes replaced).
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
    file's size when scanned.
    """

    records: tuple[dict[str, Any], ...]
    torn_tail: bool
    bad_lines: tuple[BadLine, ...]
    size_bytes: int = 0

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
    """Parse a journal's bytes (see :func:`read_journal`)."""
    records: list[dict[str, Any]] = []
    bad: list[BadLine] = []
    lines = data.split(b"\n")
    torn = lines[-1] != b""
    if not torn:
        lines.pop()  # the empty string after the final newline
    for i, raw in enumerate(lines, start=1):
        excerpt = raw[:200].decode("utf-8", errors="replace")
        is_tail = torn and i == len(lines)
        try:
            obj = json.loads(raw.decode("ascii"), parse_constant=_parse_constant)
        except (UnicodeDecodeError, ValueError) as exc:
            what = "torn last line (no newline)" if is_tail else "not JSON"
            bad.append(BadLine(i, f"{what}: {exc}", excerpt))
            continue
        reason = _validate_record(obj)
        if reason is not None:
            bad.append(BadLine(i, reason, excerpt))
            continue
        records.append(obj)
    return JournalScan(tuple(records), torn, tuple(bad), len(data))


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
    fsync'd), locked, scanned (:attr:`scan`), and a torn tail is ended with a newline.
    Raises :class:`JournalError` if the file is locked by another writer or cannot be opened.
    Use as a context manager or call :meth:`close` (idempotent).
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
        created = not self.path.exists()
        try:
            fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_CLOEXEC, 0o644)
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
            self.scan = read_journal(self.path)
            self._next_seq = self.scan.next_seq
            # After a failed write the file may end mid-line: start the next record afresh.
            self._needs_newline = self.scan.torn_tail
            if self._needs_newline:
                self._write(b"\n")
                self._needs_newline = False
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ writing
    def append(self, record_type: str, payload: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """Write one record durably (per the fsync policy) and return it.

        ``record_type`` must match ``[a-z_]+``; ``payload`` maps string keys (not ``seq``,
        ``t_wall_s``, ``t_mono_s``, ``type``) to JSON-serialisable values (numpy arrays and
        scalars, enums and paths are converted; NaN/inf are rejected). A rejected record
        raises :class:`JournalError` and writes nothing; an I/O error raises
        :class:`JournalError` and does not consume a sequence number.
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
            record: dict[str, Any] = {
                "seq": self._next_seq,
                "t_wall_s": float(self._wall()),
                "t_mono_s": float(self._mono()),
                "type": record_type,
                **body,
            }
            line = encode_record(record)
            if self._needs_newline:
                line = b"\n" + line
            try:
                self._write(line)
            except JournalError:
                self._needs_newline = True
                raise
            self._needs_newline = False
            self._next_seq += 1
        return json.loads(line)  # type: ignore[no-any-return]

    def _write(self, data: bytes) -> None:
        """One ``os.write`` of ``data`` (looping only on a short write), then fsync."""
        view = memoryview(data)
        try:
            while view:
                n = os.write(self._fd, view)
                view = view[n:]
            if self.fsync_policy is FsyncPolicy.ALWAYS:
                os.fsync(self._fd)
        except OSError as exc:
            raise JournalError(f"journal {self.path}: write failed ({exc})") from exc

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
