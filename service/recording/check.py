"""Reading a recording back: does it load, is it complete, what does it hold.

Read with rerun's own Python reader, ``rerun.chunk.RrdReader`` (rerun-sdk 0.41, no extra):
it decodes every chunk of the file in this process, with no ``rerun`` subprocess and no text
output to parse. The ``rerun-sdk[catalog]`` extra is not needed: its ``CatalogClient`` reads
datasets from a catalog server (``rerun.server.Server``, started for the purpose), which is
the way to query *many* recordings with DataFusion, not to check one file; and the older
``rerun.dataframe.load_recording`` is gone from 0.41.

Completeness (rerun 0.41's framing, pinned with the SDK): a file is the 12-byte header
``RRF2`` + version + options, then messages, each a little-endian u64 kind and a u64 length
followed by that many bytes; a closed file ends with an end-of-stream message, the footer
(the manifest the reader uses for random access) and a 32-byte trailer that ends in
``RRF2FOOT`` and a u32 version. :func:`footer_state` reads only the trailer and the message
headers (no decoding): what :meth:`OperationRecorder.close` checks. A file cut by a crash
or a full disk may end inside a message; the reader refuses such a file whole, so
:func:`check_recording` reads the complete messages before the cut and says how many bytes
were lost.
"""

from __future__ import annotations

import contextlib
import enum
import os
import struct
import tempfile
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray
from rerun.chunk import RrdReader

FloatArray = NDArray[np.float64]

__all__ = [
    "RecordingStatus",
    "RecordingSummary",
    "Series",
    "check_recording",
    "footer_state",
    "read_events",
    "read_series",
]

_MAGIC = b"RRF2"
_HEADER_BYTES = 12
_TRAILER_MAGIC = b"RRF2FOOT"
_TRAILER_BYTES = 32
_MESSAGE_HEADER = struct.Struct("<QQ")
_END_OF_STREAM = 0

FooterState = Literal["complete", "no_footer", "torn", "empty", "missing", "not_rrd"]


def _scan(data: bytes) -> tuple[int, bool]:
    """Offset just after the last whole message, and whether an end-of-stream message was
    seen. ``data`` starts with the file header."""
    off = _HEADER_BYTES
    ended = False
    while off + _MESSAGE_HEADER.size <= len(data):
        kind, length = _MESSAGE_HEADER.unpack_from(data, off)
        end = off + _MESSAGE_HEADER.size + length
        if end > len(data):
            break
        off = end
        if kind == _END_OF_STREAM:
            ended = True
            break
    return off, ended


def footer_state(path: str | os.PathLike[str]) -> tuple[FooterState, str]:
    """Whether ``path`` ends as a closed rerun 0.41 recording, and why not.

    ``complete``: header, whole messages, end-of-stream and trailer. ``no_footer``: whole
    messages but no end (the writer was not closed: killed, or still writing). ``torn``: the
    last message is cut (a crash or a failed write mid-message). ``empty``, ``missing``,
    ``not_rrd``: as named. Reads the trailer, and the message headers only when the trailer
    is absent.
    """
    p = Path(path)
    try:
        size = p.stat().st_size
        if size == 0:
            return "empty", f"{p.name} is empty (0 bytes): nothing was written"
        with p.open("rb") as fh:
            head = fh.read(_HEADER_BYTES)
            if not head.startswith(_MAGIC):
                return "not_rrd", f"{p.name} does not start with the rerun magic {_MAGIC!r}"
            if size >= _HEADER_BYTES + _TRAILER_BYTES:
                fh.seek(size - _TRAILER_BYTES)
                if fh.read(_TRAILER_BYTES)[-12:-4] == _TRAILER_MAGIC:
                    return "complete", f"{p.name} is complete ({size} bytes, footer present)"
            fh.seek(0)
            data = fh.read()
    except FileNotFoundError:
        return "missing", f"{p}: no such file"
    except OSError as exc:
        return "missing", f"{p}: {type(exc).__name__}: {exc}"
    whole, _ = _scan(data)
    if whole < len(data):
        return "torn", (
            f"{p.name} ends inside a message: {len(data) - whole} of {len(data)} bytes are "
            "unreadable (a write failed or the writer was killed) and there is no footer"
        )
    return "no_footer", (
        f"{p.name} has no footer ({len(data)} bytes of whole messages): the writer was not "
        "closed (killed, or still writing) and its last buffered writes may be lost"
    )


class RecordingStatus(enum.Enum):
    """Outcome of :func:`check_recording`."""

    OK = "ok"
    """Loads, footer present (the recorder was closed)."""
    NO_FOOTER = "no_footer"
    """Loads, but the footer is missing or the last message is cut: the writer died or was
    never closed (tail lost)."""
    UNREADABLE = "unreadable"
    """Not a loadable .rrd file."""
    MISSING = "missing"
    """No such file."""


@dataclass(frozen=True)
class RecordingSummary:
    """What a recording holds, read back with ``rerun.chunk.RrdReader``.

    ``entity_paths`` (without the leading ``/``, rerun's ``__properties`` excluded);
    ``chunks_per_entity`` and ``rows_per_entity`` (temporal rows; static rows are in
    ``n_static``); ``timelines`` (``op_time``, ``monotonic``, ``log_time``);
    ``time_range_s`` per duration timeline (first, last) in seconds and ``time_range_ns``
    per timeline (first, last) as rerun stores it (ns; ``log_time`` since the epoch);
    ``components``
    (``Archetype:field``); ``n_chunks``, ``n_rows`` (all rows, static included);
    ``blueprint_views``: the view names of the file's blueprint in layout order (empty when
    it has none); ``size_bytes``; ``lost_bytes`` (a torn tail).
    """

    status: RecordingStatus
    reason: str
    path: Path
    size_bytes: int = 0
    n_chunks: int = 0
    n_rows: int = 0
    n_static: int = 0
    entity_paths: tuple[str, ...] = ()
    chunks_per_entity: dict[str, int] = field(default_factory=dict)
    rows_per_entity: dict[str, int] = field(default_factory=dict)
    timelines: tuple[str, ...] = ()
    time_range_s: dict[str, tuple[float, float]] = field(default_factory=dict)
    time_range_ns: dict[str, tuple[int, int]] = field(default_factory=dict)
    components: tuple[str, ...] = ()
    blueprint_views: tuple[str, ...] = ()
    lost_bytes: int = 0

    @property
    def ok(self) -> bool:
        """True when the file loads and is complete."""
        return self.status is RecordingStatus.OK

    @property
    def readable(self) -> bool:
        """True when the file loads, complete or not."""
        return self.status in (RecordingStatus.OK, RecordingStatus.NO_FOOTER)

    @property
    def has_blueprint(self) -> bool:
        return bool(self.blueprint_views)


@contextlib.contextmanager
def _readable(path: Path, state: FooterState) -> Iterator[tuple[Path, int]]:
    """``path`` itself, or (torn file) a temporary copy of its whole messages; and the
    number of bytes left out."""
    if state != "torn":
        yield path, 0
        return
    data = path.read_bytes()
    whole, _ = _scan(data)
    fd, tmp = tempfile.mkstemp(suffix=".rrd")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data[:whole])
        yield Path(tmp), len(data) - whole
    finally:
        with contextlib.suppress(OSError):
            os.unlink(tmp)


def _open(path: Path) -> RrdReader:
    with warnings.catch_warnings():  # "no footer/manifest" is what footer_state reports
        warnings.simplefilter("ignore")
        return RrdReader(path)


def check_recording(path: str | os.PathLike[str]) -> RecordingSummary:
    """Read an ``.rrd`` file back (every chunk decoded) and summarise it. Never raises for a
    bad file: the :class:`RecordingSummary` status and reason say what is wrong.
    """
    p = Path(path)
    state, why = footer_state(p)
    if state == "missing":
        return RecordingSummary(RecordingStatus.MISSING, why, p)
    size = p.stat().st_size
    if state in ("empty", "not_rrd"):
        return RecordingSummary(
            RecordingStatus.UNREADABLE, f"{p}: not an .rrd recording: {why}", p, size_bytes=size
        )
    try:
        with _readable(p, state) as (src, lost):
            reader = _open(src)
            recordings = reader.recordings()
            if not recordings:
                raise ValueError("the file holds no recording")
            entities: dict[str, list[int]] = {}
            n_chunks = n_rows = n_static = 0
            timelines: set[str] = set()
            ranges: dict[str, tuple[float, float]] = {}
            ranges_ns: dict[str, tuple[int, int]] = {}
            components: set[str] = set()
            for chunk in reader.stream(store=recordings[0]):
                path_ = str(chunk.entity_path).lstrip("/")
                rows = int(chunk.num_rows)
                n_chunks += 1
                n_rows += rows
                if path_.startswith("__"):
                    continue
                counts = entities.setdefault(path_, [0, 0])
                counts[0] += 1
                if chunk.is_static:
                    n_static += rows
                else:
                    counts[1] += rows
                batch = chunk.to_record_batch()
                for i, f in enumerate(batch.schema):
                    md = f.metadata or {}
                    kind = md.get(b"rerun:kind")
                    if kind == b"data" and b"rerun:component" in md:
                        components.add(md[b"rerun:component"].decode())
                    elif kind == b"index":
                        timelines.add(f.name)
                        if not rows:
                            continue
                        ns = batch.column(i).cast(pa.int64()).to_numpy(zero_copy_only=False)
                        lo_ns, hi_ns = int(ns.min()), int(ns.max())
                        old_ns = ranges_ns.get(f.name, (lo_ns, hi_ns))
                        ranges_ns[f.name] = (min(old_ns[0], lo_ns), max(old_ns[1], hi_ns))
                        if pa.types.is_duration(f.type):
                            lo, hi = ranges_ns[f.name]
                            ranges[f.name] = (lo * 1e-9, hi * 1e-9)
            views = _blueprint_views(reader)
    except Exception as exc:  # the reader raises RuntimeError for anything it cannot decode
        return RecordingSummary(
            RecordingStatus.UNREADABLE,
            f"{p}: {type(exc).__name__}: {exc}",
            p,
            size_bytes=size,
        )
    status = RecordingStatus.OK if state == "complete" else RecordingStatus.NO_FOOTER
    reason = "verified: loads and has its footer" if state == "complete" else f"loads but {why}"
    return RecordingSummary(
        status,
        reason,
        p,
        size_bytes=size,
        n_chunks=n_chunks,
        n_rows=n_rows,
        n_static=n_static,
        entity_paths=tuple(sorted(entities)),
        chunks_per_entity={k: v[0] for k, v in entities.items()},
        rows_per_entity={k: v[1] for k, v in entities.items()},
        timelines=tuple(sorted(timelines)),
        time_range_s=ranges,
        time_range_ns=ranges_ns,
        components=tuple(sorted(components)),
        blueprint_views=views,
        lost_bytes=lost,
    )


def _data_columns(batch: pa.RecordBatch) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for i, f in enumerate(batch.schema):
        md = f.metadata or {}
        if md.get(b"rerun:kind") == b"data" and b"rerun:component" in md:
            out[md[b"rerun:component"].decode()] = batch.column(i).to_pylist()
    return out


def _blueprint_views(reader: RrdReader) -> tuple[str, ...]:
    """The blueprint's view names, in layout order (depth first through the containers)."""
    stores = reader.blueprints()
    if not stores:
        return ()
    props: dict[str, dict[str, Any]] = {}
    for chunk in reader.stream(store=stores[-1]):
        props.setdefault(str(chunk.entity_path).lstrip("/"), {}).update(
            _data_columns(chunk.to_record_batch())
        )

    def first(values: Any) -> Any:
        """The innermost first value of nested lists (a component row of one value)."""
        while isinstance(values, list) and values:
            values = values[-1] if isinstance(values[-1], list) else values[0]
        return values

    root = props.get("viewport", {}).get("ViewportBlueprint:root_container")
    if not root:
        return ()
    row = root[-1]
    uid = bytes(row[-1] if row and isinstance(row[-1], list) else row)
    names: list[str] = []

    def walk(path: str, depth: int) -> None:
        node = props.get(path, {})
        if "ViewBlueprint:display_name" in node:
            names.append(str(first(node["ViewBlueprint:display_name"])))
            return
        contents = node.get("ContainerBlueprint:contents")
        if contents and depth < 32:
            for child in contents[-1]:
                walk(str(child).lstrip("/"), depth + 1)

    walk(f"container/{_uuid(uid)}", 0)
    return tuple(names)


def _uuid(b: bytes) -> str:
    h = b.hex()
    return f"{h[:8]}-{h[8:12]}-{h[12:16]}-{h[16:20]}-{h[20:]}"


@dataclass(frozen=True)
class Series:
    """One entity's temporal rows on a timeline: ``t_s`` (N,) seconds, sorted, and
    ``values`` (N, k) floats (Scalars: k series; Points3D: 3 per point, first point)."""

    t_s: FloatArray
    values: FloatArray


def read_series(
    path: str | os.PathLike[str],
    entities: Sequence[str],
    *,
    timeline: str = "op_time",
    component: str | None = None,
) -> dict[str, Series]:
    """The temporal rows of ``entities`` (paths without the leading ``/``) on ``timeline``.

    ``component``: the column to read (default: ``Scalars:scalars``, else the first data
    column). Rows are sorted by time; entities with no rows are left out. Raises
    ``ValueError`` if the file cannot be read (use :func:`check_recording` first).
    """
    p = Path(path)
    state, why = footer_state(p)
    if state in ("missing", "empty", "not_rrd"):
        raise ValueError(f"cannot read {p}: {why}")
    wanted = {e.lstrip("/") for e in entities}
    parts: dict[str, list[tuple[FloatArray, list[Any]]]] = {}
    with _readable(p, state) as (src, _):
        reader = _open(src)
        for chunk in reader.stream(store=reader.recordings()[0]):
            ent = str(chunk.entity_path).lstrip("/")
            if ent not in wanted or chunk.is_static:
                continue
            batch = chunk.to_record_batch()
            names = batch.schema.names
            if timeline not in names:
                continue
            t = batch.column(names.index(timeline)).cast(pa.int64()).to_numpy(zero_copy_only=False)
            cols = _data_columns(batch)
            key = (
                component
                if component is not None
                else ("Scalars:scalars" if "Scalars:scalars" in cols else next(iter(cols), None))
            )
            if key is None or key not in cols:
                continue
            parts.setdefault(ent, []).append((t.astype(np.float64) * 1e-9, cols[key]))
    out: dict[str, Series] = {}
    for ent, chunks in parts.items():
        t = np.concatenate([c[0] for c in chunks])
        rows = [_row_values(v) for c in chunks for v in c[1]]
        width = max((len(r) for r in rows), default=0)
        values = np.full((len(rows), width), np.nan)
        for i, r in enumerate(rows):
            values[i, : len(r)] = r
        order = np.argsort(t, kind="stable")
        out[ent] = Series(t[order], values[order])
    return out


def _row_values(v: Any) -> list[float]:
    """A row's component value as floats: scalars as they are, points and strips by their
    first point."""
    if v is None:
        return []
    vals = list(v) if isinstance(v, list | tuple) else [v]
    while vals and isinstance(vals[0], list | tuple):
        vals = list(vals[0])
    return [float("nan") if x is None else float(x) for x in vals]


def read_events(
    path: str | os.PathLike[str], entity: str, *, timeline: str = "op_time"
) -> list[tuple[float, str]]:
    """The TextLog rows of ``entity`` as ``(t_s, text)`` on ``timeline``, sorted by time.
    Raises ``ValueError`` if the file cannot be read."""
    p = Path(path)
    state, why = footer_state(p)
    if state in ("missing", "empty", "not_rrd"):
        raise ValueError(f"cannot read {p}: {why}")
    out: list[tuple[float, str]] = []
    with _readable(p, state) as (src, _):
        reader = _open(src)
        for chunk in reader.stream(store=reader.recordings()[0]):
            if str(chunk.entity_path).lstrip("/") != entity.lstrip("/") or chunk.is_static:
                continue
            batch = chunk.to_record_batch()
            if timeline not in batch.schema.names:
                continue
            t = (
                batch.column(batch.schema.names.index(timeline))
                .cast(pa.int64())
                .to_numpy(zero_copy_only=False)
            )
            texts = _data_columns(batch).get("TextLog:text", [])
            for ti, txt in zip(t.tolist(), texts, strict=False):
                out.append((float(ti) * 1e-9, str(txt[0] if isinstance(txt, list) else txt)))
    return sorted(out)
