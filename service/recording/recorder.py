"""The rerun recording of one operation: best-effort telemetry (the journal is the record of
truth, :mod:`service.journal`).

Each :class:`OperationRecorder` owns its own ``rr.RecordingStream`` (never rerun's global
one) saved to ``<out_dir>/<UTC timestamp>-<operation_id>.rrd`` with the layout of
:func:`.layout.operation_blueprint`; the name is reserved with ``O_EXCL`` first, so a
recording never overwrites another (``rr.save`` would). Every method catches every
exception, logs it once per kind through :mod:`logging`, counts it in
:attr:`OperationRecorder.error_counts` and re-raises only when ``strict=True`` (tests):
telemetry never takes the host down (CODE_STYLE "Results and errors"). What was lost is not
silent: :meth:`OperationRecorder.report` (and :meth:`~OperationRecorder.close`) return a
:class:`RecordingReport` naming it, for the operation's final result.

**Clock.** With ``started_s`` (the operation's start, ``time.monotonic()`` seconds) every
``t_s`` the recorder is given is ``time.monotonic()`` seconds, as the control process's
telemetry and the service's messages carry it, and every temporal row is on both timelines,
``op_time = t_s - started_s`` and ``monotonic = t_s`` (:mod:`.layout`). Without it (the
service before the control process: legacy) ``t_s`` is seconds since the operation started
and only ``op_time`` is logged. The recorder reads no clock for data, only for the file
name.

**Per cycle.** :meth:`OperationRecorder.log_cycles` takes a batch of control cycles (the
control process's telemetry ring, drained a few times a second) and logs, one row per
cycle, the forceps, the arm's links, the tip and its trail, the pivot-error segment and the
joint-space point (forward kinematics of the measured joints, computed here, in the
service), and the time series (per joint planned/setpoint/measured, tracking error, pivot
error and clearance with their limit lines, phase changes), each with one
``rr.send_columns`` call. :meth:`~OperationRecorder.log_cycle` (one cycle, buffered) is the
older per-call interface, kept for callers inside a control loop: its batch is sent one
column per later call.

rerun-sdk is pinned to 0.41 (``.rrd`` files open only in the adjacent minor version); writes
are batched (about 0.2 s) and not fsync'd, and a SIGKILL loses the tail:
:func:`.check.check_recording` reports such a file as ``NO_FOOTER``.
"""

from __future__ import annotations

import contextlib
import enum
import logging
import math
import os
import threading
import uuid
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

import numpy as np
import rerun as rr
from numpy.typing import ArrayLike, NDArray

from planning.cspace import BoundaryMesh
from planning.planner import PlanResult
from safety.config import SafetyLimits
from safety.geometry import ClearanceModel
from service.recording import drawing, layout
from service.recording.arm import ArmLike
from service.recording.check import footer_state
from service.recording.cycles import CycleColumns, Cycles, Job, time_columns, validate
from service.recording.drawing import safe_name
from service.recording.layout import (
    JOINT_NAMES,
    MONOTONIC_TIMELINE,
    TIMELINE,
    joint_entity,
)

FloatArray = NDArray[np.float64]

__all__ = [
    "DEFAULT_CYCLE_FLUSH",
    "MAX_ERROR_MESSAGES",
    "OperationRecorder",
    "RecordingReport",
    "RecordingState",
]

log = logging.getLogger("service.recording")

MAX_ERROR_MESSAGES = 200
"""At most this many messages are kept in :attr:`OperationRecorder.errors` (all are counted)."""

DEFAULT_CYCLE_FLUSH = 250
"""Cycles :meth:`OperationRecorder.log_cycle` buffers before a batch is sent (0.5 s at
500 Hz); the batch is then sent one column per later call."""


class RecordingState(enum.Enum):
    """What became of a recording (:class:`RecordingReport`)."""

    OK = "ok"
    """Every call was recorded and the file is complete (closed, footer written)."""
    DEGRADED = "degraded"
    """The file is complete but some calls failed: part of the data is missing."""
    TRUNCATED = "truncated"
    """The file lacks its end (a write failed, e.g. disk full, or it was never closed)."""
    FAILED = "failed"
    """No usable file: it could not be created, or nothing could be written."""
    DISABLED = "disabled"
    """Recording is turned off (``settings.record = false``)."""


@dataclass(frozen=True)
class RecordingReport:
    """A recording's outcome, for the operation's final result and the journal.

    ``state``; ``reason`` names what was lost and why (``"3 log_cycles calls failed
    (ValueError: ...): those cycles are missing"``); ``path`` (None if there is no file);
    ``n_cycles`` the cycles recorded; ``errors`` the failed calls; ``size_bytes``.
    """

    state: RecordingState
    reason: str
    path: str | None
    n_cycles: int = 0
    errors: int = 0
    size_bytes: int = 0

    @property
    def ok(self) -> bool:
        return self.state is RecordingState.OK

    @classmethod
    def disabled(cls, reason: str = "recording is turned off (record = false)") -> RecordingReport:
        return cls(RecordingState.DISABLED, reason, None)

    def to_json(self) -> dict[str, Any]:
        """``{"state", "reason", "path", "n_cycles", "errors", "size_bytes"}``."""
        return {
            "state": self.state.value,
            "reason": self.reason,
            "path": self.path,
            "n_cycles": self.n_cycles,
            "errors": self.errors,
            "size_bytes": self.size_bytes,
        }


# --------------------------------------------------------------------------- recorder
class OperationRecorder:
    """Best-effort rerun recording of one operation.

    ``out_dir`` is created if needed; the file is :attr:`path`
    (``<out_dir>/<YYYYmmddTHHMMSS.ffffffZ>-<operation_id>.rrd``, with ``-1``, ``-2``, ... if
    taken; ``operation_id`` characters outside ``[A-Za-z0-9._-]`` become ``_``).

    ``started_s``: the operation's start, ``time.monotonic()`` seconds; with it every
    ``t_s`` given to the recorder is ``time.monotonic()`` seconds and rows carry both
    timelines (module docstring). ``kinematics``: the arm (``planning.kinematics.
    SaroaKinematics``); without it cycles are recorded as time series only (no forceps, no
    arm). ``limits``: the monitor's limits drawn as lines (default ``SafetyLimits()``; a
    realignment passes ``safety.realign.realignment_limits(...)``).

    ``strict=True`` re-raises every error (tests); otherwise a failure is logged once per
    kind, recorded in :attr:`errors` (the first :data:`MAX_ERROR_MESSAGES` messages; every
    one is counted in :attr:`error_counts`) and the call returns. If the file cannot be
    created the recorder is disabled (:attr:`enabled` False) and every method is a no-op.
    ``cycle_flush_every``: cycles buffered by :meth:`log_cycle` before a batch is sent.
    Thread-safe. Use as a context manager or call :meth:`close` (idempotent).
    """

    def __init__(
        self,
        out_dir: str | os.PathLike[str],
        operation_id: str,
        *,
        started_s: float | None = None,
        kinematics: ArmLike | None = None,
        limits: SafetyLimits | None = None,
        application_id: str = "saroa",
        strict: bool = False,
        cycle_flush_every: int = DEFAULT_CYCLE_FLUSH,
    ) -> None:
        self.operation_id = operation_id
        self.strict = strict
        self.started_s = None if started_s is None else float(started_s)
        self.kinematics = kinematics
        self.limits = limits if limits is not None else SafetyLimits()
        self.errors: list[str] = []
        self.error_counts: dict[str, int] = {}
        self.path: Path | None = None
        self.n_cycles = 0
        self.t_range_s: tuple[float, float] | None = None
        """First and last ``op_time`` recorded, s."""
        self._stream: rr.RecordingStream | None = None
        self._lock = threading.RLock()
        self._closed = False
        self._columns = CycleColumns(kinematics, self.limits)
        self._sink = _Sink(self)
        self._report: RecordingReport | None = None
        n = int(cycle_flush_every)
        self._flush_every = max(1, n)
        self._buffer: list[tuple[float, FloatArray, FloatArray, float, float]] = []
        self._last_batch: Cycles | None = None
        self._pending: list[Job] = []
        try:
            if n < 1:
                raise ValueError(f"cycle_flush_every = {cycle_flush_every} must be >= 1")
            if self.started_s is not None and not math.isfinite(self.started_s):
                raise ValueError(f"started_s = {started_s} s must be finite")
            self.path = _reserve_path(Path(out_dir), operation_id)
            stream = rr.RecordingStream(
                application_id, recording_id=f"{safe_name(operation_id)}-{uuid.uuid4()}"
            )
            stream.save(self.path, default_blueprint=layout.operation_blueprint())
            self._stream = stream
            stream.send_recording_name(operation_id)
            self._warm_up()
            self._log_static_layout()
        except Exception as exc:
            self._abandon()
            self._fail("open", exc)

    def _abandon(self) -> None:
        """After a failed open: finish what was started, drop a reserved empty file."""
        stream, self._stream = self._stream, None
        if stream is not None:
            with contextlib.suppress(Exception):
                stream.disconnect()
        if self.path is not None:
            with contextlib.suppress(OSError):
                if self.path.stat().st_size == 0:
                    self.path.unlink()  # the reserved name was never written
                    self.path = None

    # ------------------------------------------------------------ error handling
    def _fail(self, kind: str, exc: BaseException) -> None:
        msg = f"{kind}: {type(exc).__name__}: {exc}"
        count = self.error_counts.get(kind, 0)
        self.error_counts[kind] = count + 1
        if len(self.errors) < MAX_ERROR_MESSAGES:
            self.errors.append(msg)
        if count == 0:
            log.warning(
                "rerun recording %s: %s (further %s errors are counted, not logged)",
                self.path or self.operation_id,
                msg,
                kind,
            )
        if self.strict:
            raise exc

    @property
    def enabled(self) -> bool:
        """True while the recording is open and writing."""
        return self._stream is not None and not self._closed

    def _log(self, entity: str, data: Any, *, static: bool = False) -> None:
        assert self._stream is not None
        self._stream.log(entity, data, static=static, strict=self.strict)

    def _send(self, entity: str, times: Sequence[Any], columns: Any) -> None:
        assert self._stream is not None
        self._stream.send_columns(entity, indexes=times, columns=columns, strict=self.strict)

    def _warm_up(self) -> None:
        # The first columnar build costs ~100 ms (lazy init in rerun); pay it here, not in
        # the first batch.
        rr.Scalars.columns(scalars=np.zeros((1, 5)))
        rr.TimeColumn(TIMELINE, duration=np.zeros(1))

    def _log_all(self, items: list[drawing.Drawn]) -> None:
        for entity, data in items:
            self._log(entity, data, static=True)

    def _log_static_layout(self) -> None:
        self._log_all(drawing.styles(self.limits))
        if self.kinematics is not None:
            self._log_all(drawing.arm_drawing(self.kinematics))

    # ------------------------------------------------------------ static content
    def log_scene(self, scene: Any, boundary_mesh: BoundaryMesh | None = None) -> None:
        """The scene in the patient frame (mm) and, if given, ``dQ_a`` in joint space (rad).

        ``scene``: anything with ``primitives`` of ellipsoids (``name``, ``kind``,
        ``center_mm`` (3,), ``radii_mm`` (3,)), e.g. :class:`planning.scene.AnalyticScene`,
        or with ``surfaces`` carrying ``name``, ``kind``, ``vertices_mm`` (V, 3) and
        ``faces`` (F, 3); and ``port_mm`` (3,). The cavity wall is drawn as a wireframe,
        organs as meshes. The scene also gives the exact clearance of each later cycle.
        ``boundary_mesh``: the joint-space boundary from :func:`planning.cspace.map_boundary`
        (``q_rad`` (M, 3), ``triangles`` (T, 3), ``primitive`` (M,)).
        """
        with self._lock:
            if not self.enabled:
                return
            try:
                self._log_all(drawing.scene_drawing(scene))
                self._columns.clearance = ClearanceModel.from_scene(scene)
                if boundary_mesh is not None:
                    self._log_all(drawing.boundary_drawing(boundary_mesh))
            except Exception as exc:
                self._fail("log_scene", exc)

    def log_roadmap(
        self,
        nodes: ArrayLike,
        edges: ArrayLike,
        *,
        space: Literal["joint", "position"] = "joint",
    ) -> None:
        """A roadmap's edges as line segments, static.

        ``nodes`` (n, 3): q1..q3 rad for ``space="joint"`` (under ``joint_space/roadmap``),
        tip positions mm in the patient frame for ``space="position"`` (``patient/roadmap``);
        ``edges`` (E, 2) node indices. Hidden by default in the layout (toggle in the
        viewer).
        """
        with self._lock:
            if not self.enabled:
                return
            try:
                self._log_all(drawing.roadmap_drawing(nodes, edges, space))
            except Exception as exc:
                self._fail("log_roadmap", exc)

    def log_plan(self, plan: PlanResult) -> None:
        """A plan in both spaces, static: the tip and wrist paths (M, 3) mm in the patient
        frame with the start and goal marked, the q1..q3 path (M, 3) rad with its Dijkstra
        nodes and spline knots in joint space, and the status and reason as text. A failed
        plan logs only its status.
        """
        with self._lock:
            if not self.enabled:
                return
            try:
                self._log_all(drawing.plan_drawing(plan))
            except Exception as exc:
                self._fail("log_plan", exc)

    # ------------------------------------------------------------ time
    def _times(self, t_s: ArrayLike) -> tuple[FloatArray, FloatArray | None]:
        """(op_time, monotonic or None) of times given in this recorder's clock."""
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        if not np.all(np.isfinite(t)):
            raise ValueError("t_s holds NaN or inf: times must be finite seconds")
        if self.started_s is None:
            return t, None
        return t - self.started_s, t

    def set_started(self, started_s: float) -> None:
        """Give the operation's start (``time.monotonic()`` s) to a recorder opened without
        one: the service opens the recording while it prepares the operation, before it is
        accepted. From then on every ``t_s`` is on the ``time.monotonic()`` clock. Refused
        (an error, as every other; raised when ``strict``) once a start is set or a timed
        row was logged on the other clock: one recording, one clock."""
        with self._lock:
            try:
                t = float(started_s)
                if not math.isfinite(t):
                    raise ValueError(f"started_s = {started_s} s must be finite")
                if self.started_s is not None:
                    raise ValueError(f"started_s is already {self.started_s} s")
                if self.t_range_s is not None or self._buffer or self._pending:
                    raise ValueError("rows on op_time were logged before the start was set")
                self.started_s = t
            except Exception as exc:
                self._fail("set_started", exc)

    def _set_time(self, t_op: float, t_mono: float | None) -> None:
        assert self._stream is not None
        self._stream.set_time(TIMELINE, duration=t_op)
        if t_mono is not None:
            self._stream.set_time(MONOTONIC_TIMELINE, duration=t_mono)

    def _extend_range(self, lo: float, hi: float) -> None:
        if self.t_range_s is None:
            self.t_range_s = (lo, hi)
        else:
            self.t_range_s = (min(self.t_range_s[0], lo), max(self.t_range_s[1], hi))

    # ------------------------------------------------------------ time series
    def log_trajectory(
        self,
        t_s: ArrayLike,
        q_rad: ArrayLike,
        qd_rad_s: ArrayLike,
        qdd_rad_s2: ArrayLike,
        *,
        entity: str = "trajectory",
        start_s: float = 0.0,
    ) -> None:
        """The timed trajectory as columns: sample ``k`` at ``start_s + t_s[k]`` (the
        recorder's clock); ``t_s`` (K,) s; ``q_rad`` (K, 5) rad, ``qd_rad_s`` (K, 5) rad/s,
        ``qdd_rad_s2`` (K, 5) rad/s^2, all five joints. Logged under ``<entity>/q_rad`` ...
        and per joint as ``joints/q<k>/planned`` (a resumed segment's, ``entity =
        "trajectory/segment_<n>"``, as ``joints/q<k>/planned/segment_<n>``).

        ``start_s``: when the segment's first setpoint went out (with ``started_s``, a
        ``time.monotonic()`` value: the ``t_s`` of the segment's first telemetry row).
        """
        with self._lock:
            if not self.enabled:
                return
            try:
                t_rel = np.asarray(t_s, dtype=np.float64).reshape(-1)
                k = t_rel.shape[0]
                cols = {
                    f"{entity}/q_rad": _joint_rows("q_rad", q_rad, k),
                    f"{entity}/qd_rad_s": _joint_rows("qd_rad_s", qd_rad_s, k),
                    f"{entity}/qdd_rad_s2": _joint_rows("qdd_rad_s2", qdd_rad_s2, k),
                }
                if k == 0:
                    return
                t_op, t_mono = self._times(t_rel + float(start_s))
                self._extend_range(float(t_op.min()), float(t_op.max()))
                times = time_columns(t_op, t_mono)
                for path, values in cols.items():
                    self._send(path, times, rr.Scalars.columns(scalars=values))
                suffix = "" if entity == "trajectory" else "/" + entity.rsplit("/", 1)[-1]
                q = cols[f"{entity}/q_rad"]
                for j, name in enumerate(JOINT_NAMES):
                    self._send(
                        joint_entity(name, "planned") + suffix,
                        times,
                        rr.Scalars.columns(scalars=q[:, j].copy()),
                    )
            except Exception as exc:
                self._fail("log_trajectory", exc)

    def log_cycles(
        self,
        *,
        t_s: ArrayLike,
        setpoint_rad: ArrayLike,
        measured_rad: ArrayLike,
        pivot_error_mm: ArrayLike,
        clearance_mm: ArrayLike,
        kind: ArrayLike,
    ) -> int:
        """A batch of N control cycles, oldest first, one row per cycle on every per-cycle
        entity. Returns the number of cycles recorded (0 when disabled or on error).

        ``t_s`` (N,) s: each cycle's start in the recorder's clock (``time.monotonic()``
        with ``started_s``), non-decreasing. ``setpoint_rad`` (N, 5): the setpoint sent that
        cycle, a NaN row where none was sent (a quick stop, holding). ``measured_rad``
        (N, 5): the measured joints (a non-finite row draws no arm for that cycle).
        ``pivot_error_mm`` (N,): the port's distance from the measured forceps axis.
        ``clearance_mm`` (N,): the monitor's clearance where it computed one (within its
        warning band), +inf (or NaN) where unknown. ``kind`` (N,) int: the cycle's phase, 0
        none (quick stop), 1 trajectory, 2 stop ramp, 3 hold/settle, 4 idle
        (:data:`.layout.PHASE_NAMES`; an unknown code is recorded, named by its number); a
        change is logged under ``events/phase``.

        The arm's forward kinematics and the exact clearance (every surface, at most every
        :data:`.layout.CLEARANCE_PERIOD_S`) are computed here. Cost: about 20
        ``send_columns`` calls and the kinematics, some milliseconds per call whatever N
        (call it a few times a second, never per cycle).
        """
        with self._lock:
            if not self.enabled:
                return 0
            try:
                batch = validate(
                    *self._times(t_s),
                    setpoint_rad,
                    measured_rad,
                    pivot_error_mm,
                    clearance_mm,
                    kind,
                )
                for job in self._batch_jobs(batch):
                    job()
                return len(batch)
            except Exception as exc:
                self._fail("log_cycles", exc)
                return 0

    def log_cycle(
        self,
        t_s: float,
        setpoint_q_rad: ArrayLike,
        measured_q_rad: ArrayLike,
        pivot_error_mm: float,
        clearance_mm: float,
    ) -> None:
        """One control cycle, buffered (the older per-call interface, for a caller inside a
        control loop): ``t_s`` in the recorder's clock, ``setpoint_q_rad`` and
        ``measured_q_rad`` (5,) rad, ``pivot_error_mm``, ``clearance_mm`` (mm, signed). Its
        phase is recorded as 1 (trajectory).

        Costs about a microsecond. Every ``cycle_flush_every`` cycles the buffer becomes a
        batch (as :meth:`log_cycles`) that the following calls send one piece each (one
        ``send_columns`` or one exact clearance, 0.1-0.9 ms), so no single call of a 500 Hz
        loop pays the whole batch; :meth:`flush` sends the rest.
        """
        with self._lock:
            if self._stream is None or self._closed:
                return
            if self._pending:
                self._run_pending(1)
            try:
                sp = np.array(setpoint_q_rad, dtype=np.float64).reshape(5)
                meas = np.array(measured_q_rad, dtype=np.float64).reshape(5)
                self._buffer.append(
                    (float(t_s), sp, meas, float(pivot_error_mm), float(clearance_mm))
                )
            except Exception as exc:
                self._fail("log_cycle", exc)
                return
            if len(self._buffer) >= self._flush_every:
                self._start_buffered_batch()

    def _start_buffered_batch(self) -> None:
        rows, self._buffer = self._buffer, []
        if not rows:
            return
        self._run_pending(len(self._pending))  # only with tiny buffers
        try:
            batch = validate(
                *self._times([r[0] for r in rows]),
                np.stack([r[1] for r in rows]),
                np.stack([r[2] for r in rows]),
                [r[3] for r in rows],
                [r[4] for r in rows],
                np.ones(len(rows), dtype=np.int8),
            )
            self._pending = self._batch_jobs(batch)
        except Exception as exc:
            self._fail("log_cycle", exc)

    def _batch_jobs(self, batch: Cycles) -> list[Job]:
        """The batch's sends, after a first job that counts it."""

        def account() -> None:
            self.n_cycles += len(batch)
            self._extend_range(float(batch.t_op_s[0]), float(batch.t_op_s[-1]))

        sends = self._columns.jobs(batch, self._sink)
        if not sends:
            return []
        self._last_batch = batch
        return [account, *sends]

    def _run_pending(self, n: int) -> None:
        for _ in range(min(n, len(self._pending))):
            job = self._pending.pop(0)
            try:
                job()
            except Exception as exc:
                self._pending.clear()
                self._fail("flush", exc)
                return

    # ------------------------------------------------------------ events
    def log_safety_event(self, t_s: float, text: str, level: str = "WARN") -> None:
        """A safety event at ``t_s`` (the recorder's clock), as a TextLog under
        ``events/safety``. ``level``: ``TRACE``, ``DEBUG``, ``INFO``, ``WARN``, ``ERROR`` or
        ``CRITICAL`` (case-insensitive; ``WARNING`` means ``WARN``).
        """
        self._event("log_safety_event", "events/safety", t_s, text, level)

    def log_operating_state(self, t_s: float, state: str, reason: str) -> None:
        """An operating-state change at ``t_s`` (the recorder's clock), as a TextLog
        ``"<state>: <reason>"`` under ``events/operating_state``.
        """
        self._event("log_operating_state", "events/operating_state", t_s, f"{state}: {reason}")

    def _event(self, kind: str, entity: str, t_s: float, text: str, level: str = "INFO") -> None:
        with self._lock:
            if not self.enabled:
                return
            try:
                lvl = str(level).upper()
                lvl = "WARN" if lvl == "WARNING" else lvl
                t_op, t_mono = self._times([t_s])
                self._set_time(float(t_op[0]), None if t_mono is None else float(t_mono[0]))
                self._extend_range(float(t_op[0]), float(t_op[0]))
                self._log(entity, rr.TextLog(str(text), level=lvl))
            except Exception as exc:
                self._fail(kind, exc)

    # ------------------------------------------------------------ outcome
    def report(self) -> RecordingReport:
        """What became of the recording so far (after :meth:`close`: the final word, with
        the file checked for its end)."""
        with self._lock:
            if self._report is not None:
                return self._report
            return self._make_report(check_file=False)

    def _make_report(self, *, check_file: bool) -> RecordingReport:
        path = str(self.path) if self.path is not None else None
        n_err = sum(self.error_counts.values())
        size = 0
        if self.path is not None:
            with contextlib.suppress(OSError):
                size = self.path.stat().st_size
        if "open" in self.error_counts or self.path is None:
            why = self.errors[0] if self.errors else "no file"
            return RecordingReport(
                RecordingState.FAILED, f"no recording: {why}", path, 0, n_err, size
            )
        if check_file:
            state, why = footer_state(self.path)
            if state != "complete":
                return RecordingReport(
                    RecordingState.TRUNCATED,
                    f"recording {self.path.name} is truncated: {why}"
                    + (f"; {self._error_summary()}" if n_err else ""),
                    path,
                    self.n_cycles,
                    n_err,
                    size,
                )
        if n_err:
            return RecordingReport(
                RecordingState.DEGRADED,
                f"recording {self.path.name} is incomplete: {self._error_summary()}",
                path,
                self.n_cycles,
                n_err,
                size,
            )
        where = "complete" if check_file else "open"
        return RecordingReport(
            RecordingState.OK,
            f"recording {self.path.name} {where}: {self.n_cycles} cycles",
            path,
            self.n_cycles,
            0,
            size,
        )

    def _error_summary(self) -> str:
        parts = [
            f"{count} {kind} call{'s' if count > 1 else ''} failed"
            for kind, count in self.error_counts.items()
        ]
        first = f" (first: {self.errors[0]})" if self.errors else ""
        return ", ".join(parts) + first + ": their data are missing"

    # ------------------------------------------------------------ lifecycle
    def flush(self) -> None:
        """Send buffered cycles and hand everything to the file writer (no fsync)."""
        with self._lock:
            if not self.enabled:
                return
            self._start_buffered_batch()
            self._run_pending(len(self._pending))
            try:
                assert self._stream is not None
                self._stream.flush(timeout_sec=10.0)
            except Exception as exc:
                self._fail("flush", exc)

    def close(self) -> RecordingReport:
        """Flush and finish the file (its footer is written), check that it ends whole, and
        return the :class:`RecordingReport`; idempotent (a second call returns the same).

        The recorder keeps its (disconnected) stream until it is itself dropped: dropping a
        ``RecordingStream`` runs rerun's native teardown with the GIL held (seen at 25-45 ms
        in the service), so an owner with a real-time thread chooses when that happens."""
        with self._lock:
            if self._closed:
                return self.report()
            if self._stream is not None:
                self._start_buffered_batch()
                self._run_pending(len(self._pending))
                if self._last_batch is not None:  # the limit lines reach the last cycle
                    try:
                        for job in self._columns.closing_jobs(self._last_batch, self._sink):
                            job()
                    except Exception as exc:
                        self._fail("close", exc)
                self.flush()
                try:
                    self._stream.disconnect()
                except Exception as exc:
                    self._fail("close", exc)
            self._closed = True
            self._report = self._make_report(check_file=self._stream is not None)
            return self._report

    def __enter__(self) -> OperationRecorder:
        return self

    def __del__(self) -> None:
        if getattr(self, "_stream", None) is not None and not getattr(self, "_closed", True):
            warnings.warn(
                f"OperationRecorder {self.path} was never closed: its tail may be lost",
                ResourceWarning,
                stacklevel=2,
            )

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


# --------------------------------------------------------------------------- helpers
class _Sink:
    """The recorder's stream as :class:`.cycles.Sink` (the recorder's lock is held)."""

    def __init__(self, rec: OperationRecorder) -> None:
        self._rec = rec

    def send(self, entity: str, times: Sequence[rr.TimeColumn], columns: Any) -> None:
        self._rec._send(entity, times, columns)

    def log_at(self, entity: str, t_op_s: float, t_mono_s: float | None, data: Any) -> None:
        self._rec._set_time(t_op_s, t_mono_s)
        self._rec._log(entity, data)


def _joint_rows(name: str, a: ArrayLike, k: int) -> FloatArray:
    """``a`` as (k, 5) float rows, or ValueError naming the quantity."""
    arr = np.asarray(a, dtype=np.float64)
    if arr.shape != (k, 5):
        raise ValueError(f"{name} shape {arr.shape}: expected ({k}, 5)")
    return arr


def _reserve_path(out_dir: Path, operation_id: str) -> Path:
    """Create ``out_dir`` and an empty, never-before-used ``.rrd`` file in it (``O_EXCL``)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S.%fZ")
    stem = f"{stamp}-{safe_name(operation_id)}"
    for k in range(10_000):
        path = out_dir / (f"{stem}.rrd" if k == 0 else f"{stem}-{k}.rrd")
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o644)
        except FileExistsError:
            continue
        os.close(fd)
        return path
    raise FileExistsError(f"{out_dir}: no free recording name for {stem}")
