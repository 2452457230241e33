"""A rerun recording of every operation: best-effort telemetry (the journal is the record of
truth, :mod:`service.journal`).

Each :class:`OperationRecorder` owns its own ``rr.RecordingStream`` (never rerun's global
one) saved to ``<out_dir>/<UTC timestamp>-<operation_id>.rrd``; the name is reserved with
``O_EXCL`` first, so a recording never overwrites another (``rr.save`` would). Every method
catches every exception, logs it once per kind through :mod:`logging`, counts it in
:attr:`OperationRecorder.errors` and re-raises only when ``strict=True`` (tests): telemetry
never takes the host down (CODE_STYLE "Results and errors").

Entity tree (patient frame mm, z up; joint space rad, axes q1, q2, q3):

* ``patient/scene/<surface>`` Mesh3D per cavity/organ ellipsoid (icosphere), static;
  ``patient/scene/port`` Points3D.
* ``patient/roadmap`` LineStrips3D (position-space roadmap edges, mm), ``.../nodes`` Points3D.
* ``patient/plan/tip_path``, ``patient/plan/wrist_path`` LineStrips3D, mm.
* ``joint_space/boundary`` Mesh3D of ``dQ_a`` (q1..q3, rad), ``.../points`` Points3D coloured
  by which surface they bound; ``joint_space/roadmap`` LineStrips3D (rad);
  ``joint_space/plan/path`` LineStrips3D, ``.../nodes`` and ``.../knots`` Points3D.
* ``plan/status`` TextLog (static).
* ``trajectory/q_rad``, ``trajectory/qd_rad_s``, ``trajectory/qdd_rad_s2``: Scalars, five
  series (q1..q5) on the ``op_time`` timeline.
* ``cycle/setpoint_q_rad``, ``cycle/measured_q_rad``, ``cycle/tracking_error_rad`` (five
  series each), ``cycle/pivot_error_mm``, ``cycle/clearance_mm``: Scalars on ``op_time``.
* ``events/safety`` and ``events/operating_state``: TextLog on ``op_time``.

``op_time`` is a duration timeline: seconds since the operation started, as passed in by the
caller (``t_s``); the recorder reads no clock for data, only for the file name.

rerun-sdk is pinned to 0.41 (``.rrd`` files open only in the adjacent minor version); writes
are batched (about 0.2 s) and not fsync'd, and a SIGKILL loses the tail: :func:`check_recording`
reports such a file as ``NO_FOOTER``.
"""

from __future__ import annotations

import contextlib
import enum
import logging
import os
import re
import subprocess
import sys
import threading
import uuid
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

import numpy as np
import rerun as rr
from numpy.typing import ArrayLike, NDArray

from planning.cspace import BoundaryMesh
from planning.planner import PlanResult

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int_]

log = logging.getLogger(__name__)

TIMELINE = "op_time"
"""The operation timeline: seconds since the operation started (a duration)."""

JOINT_NAMES = ("q1", "q2", "q3", "q4", "q5")

MAX_ERROR_MESSAGES = 200
"""At most this many messages are kept in :attr:`OperationRecorder.errors` (all are counted)."""

DEFAULT_CYCLE_FLUSH = 250
"""Cycles buffered per columnar flush (0.5 s at 500 Hz); the flush is spread over 6 calls."""

CLI_TIMEOUT_S = 60.0
"""Timeout of each ``rerun rrd`` subprocess in :func:`check_recording`."""

_SAFE_NAME = re.compile(r"[^A-Za-z0-9._-]+")

# Colours (RGBA): cavity wall translucent, organs opaque-ish; per-surface for boundary points.
_CAVITY_RGBA = (235, 190, 170, 40)
_ORGAN_RGBA = (200, 60, 60, 200)
_SURFACE_PALETTE = np.array(
    [
        (235, 190, 170, 255),
        (200, 60, 60, 255),
        (70, 130, 200, 255),
        (90, 170, 90, 255),
        (220, 170, 50, 255),
        (150, 90, 190, 255),
    ],
    dtype=np.uint8,
)
_TIP_RGBA = (30, 200, 255, 255)
_WRIST_RGBA = (255, 160, 30, 255)
_ROADMAP_RGBA = (150, 150, 150, 60)


# --------------------------------------------------------------------------- geometry
def icosphere(subdivisions: int = 3) -> tuple[FloatArray, IntArray]:
    """A unit icosphere: vertices (10 * 4**n + 2, 3) on the unit sphere and triangles
    (20 * 4**n, 3), counter-clockwise seen from outside (outward normals).
    """
    if not 0 <= subdivisions <= 7:
        raise ValueError(f"icosphere subdivisions = {subdivisions} outside [0, 7]")
    phi = (1.0 + 5.0**0.5) / 2.0
    v = np.array(
        [
            (-1, phi, 0),
            (1, phi, 0),
            (-1, -phi, 0),
            (1, -phi, 0),
            (0, -1, phi),
            (0, 1, phi),
            (0, -1, -phi),
            (0, 1, -phi),
            (phi, 0, -1),
            (phi, 0, 1),
            (-phi, 0, -1),
            (-phi, 0, 1),
        ],
        dtype=np.float64,
    )
    f = np.array(
        [
            (0, 11, 5),
            (0, 5, 1),
            (0, 1, 7),
            (0, 7, 10),
            (0, 10, 11),
            (1, 5, 9),
            (5, 11, 4),
            (11, 10, 2),
            (10, 7, 6),
            (7, 1, 8),
            (3, 9, 4),
            (3, 4, 2),
            (3, 2, 6),
            (3, 6, 8),
            (3, 8, 9),
            (4, 9, 5),
            (2, 4, 11),
            (6, 2, 10),
            (8, 6, 7),
            (9, 8, 1),
        ],
        dtype=np.int_,
    )
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    for _ in range(subdivisions):
        # one midpoint per undirected edge: edges (3F, 2) sorted -> unique ids
        e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        e_sorted = np.sort(e, axis=1)
        uniq, inverse = np.unique(e_sorted, axis=0, return_inverse=True)
        mid = v[uniq[:, 0]] + v[uniq[:, 1]]
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        m = inverse.reshape(3, -1).T + v.shape[0]  # (F, 3): midpoints of edges 01, 12, 20
        v = np.concatenate([v, mid])
        a, b, c = f[:, 0], f[:, 1], f[:, 2]
        m01, m12, m20 = m[:, 0], m[:, 1], m[:, 2]
        f = np.concatenate(
            [
                np.stack([a, m01, m20], axis=1),
                np.stack([b, m12, m01], axis=1),
                np.stack([c, m20, m12], axis=1),
                np.stack([m01, m12, m20], axis=1),
            ]
        )
    return v, f


def ellipsoid_mesh(
    center_mm: ArrayLike, radii_mm: ArrayLike, subdivisions: int = 3
) -> tuple[FloatArray, IntArray, FloatArray]:
    """Triangle mesh of an axis-aligned ellipsoid: vertices (V, 3) mm, triangles (T, 3),
    unit outward vertex normals (V, 3) (``(x - c) / r**2``, normalised). Patient frame.
    """
    c = np.asarray(center_mm, dtype=np.float64).reshape(3)
    r = np.asarray(radii_mm, dtype=np.float64).reshape(3)
    unit, tri = icosphere(subdivisions)
    verts = c + unit * r
    n = unit / r
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return verts, tri, n


def _segments(nodes: ArrayLike, edges: ArrayLike) -> FloatArray:
    """Edges (E, 2) of nodes (n, 3) as line segments (E, 2, 3)."""
    p = np.asarray(nodes, dtype=np.float64)
    e = np.asarray(edges, dtype=np.int_)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"roadmap nodes shape {p.shape}: expected (n, 3)")
    if e.size == 0:
        return np.zeros((0, 2, 3))
    if e.ndim != 2 or e.shape[1] != 2:
        raise ValueError(f"roadmap edges shape {e.shape}: expected (E, 2)")
    if e.min() < 0 or e.max() >= p.shape[0]:
        raise ValueError(f"roadmap edge index outside [0, {p.shape[0] - 1}]")
    return p[e]


def _joint_rows(name: str, a: ArrayLike, k: int) -> FloatArray:
    """``a`` as (k, 5) float rows, or ValueError naming the quantity."""
    arr = np.asarray(a, dtype=np.float64)
    if arr.shape != (k, 5):
        raise ValueError(f"{name} shape {arr.shape}: expected ({k}, 5)")
    return arr


# --------------------------------------------------------------------------- recorder
class OperationRecorder:
    """Best-effort rerun recording of one operation.

    ``out_dir`` is created if needed; the file is :attr:`path`
    (``<out_dir>/<YYYYmmddTHHMMSS.ffffffZ>-<operation_id>.rrd``, with ``-1``, ``-2``, ... if
    taken; ``operation_id`` characters outside ``[A-Za-z0-9._-]`` become ``_``).
    ``strict=True`` re-raises every error (tests); otherwise a failure is logged once per
    kind, recorded in :attr:`errors` (the first :data:`MAX_ERROR_MESSAGES` messages; every
    one is counted in :attr:`error_counts`) and the call returns. If the file cannot be
    created the recorder is disabled (:attr:`enabled` False) and every method is a no-op.
    ``cycle_flush_every``: cycles buffered by :meth:`log_cycle` before one columnar flush.
    Thread-safe. Use as a context manager or call :meth:`close` (idempotent).
    """

    def __init__(
        self,
        out_dir: str | os.PathLike[str],
        operation_id: str,
        *,
        application_id: str = "saroa",
        strict: bool = False,
        cycle_flush_every: int = DEFAULT_CYCLE_FLUSH,
    ) -> None:
        self.operation_id = operation_id
        self.strict = strict
        self.errors: list[str] = []
        self.error_counts: dict[str, int] = {}
        self.path: Path | None = None
        self._stream: rr.RecordingStream | None = None
        self._lock = threading.RLock()
        self._closed = False
        n = int(cycle_flush_every)
        self._bufs = (_CycleBuffer(max(1, n)), _CycleBuffer(max(1, n)))
        self._active = 0
        self._pending: _CycleBuffer | None = None
        self._pending_step = 0
        self._pending_time: Any = None
        self.n_cycles = 0
        self.t_range_s: tuple[float, float] | None = None
        try:
            if n < 1:
                raise ValueError(f"cycle_flush_every = {cycle_flush_every} must be >= 1")
            self.path = _reserve_path(Path(out_dir), operation_id)
            stream = rr.RecordingStream(
                application_id, recording_id=f"{_safe_name(operation_id)}-{uuid.uuid4()}"
            )
            stream.save(self.path)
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

    def _warm_up(self) -> None:
        # The first columnar build costs ~100 ms (lazy init in rerun); pay it here, not in
        # the streaming loop's first flush.
        rr.Scalars.columns(scalars=np.zeros((1, 5)))
        rr.TimeColumn(TIMELINE, duration=np.zeros(1))

    def _log_static_layout(self) -> None:
        self._log("patient", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        for entity in (
            "trajectory/q_rad",
            "trajectory/qd_rad_s",
            "trajectory/qdd_rad_s2",
            "cycle/setpoint_q_rad",
            "cycle/measured_q_rad",
            "cycle/tracking_error_rad",
        ):
            self._log(entity, rr.SeriesLines(names=list(JOINT_NAMES)), static=True)

    # ------------------------------------------------------------ static content
    def log_scene(self, scene: Any, boundary_mesh: BoundaryMesh | None = None) -> None:
        """The scene in the patient frame (mm) and, if given, ``dQ_a`` in joint space (rad).

        ``scene``: anything with ``primitives`` of ellipsoids (``name``, ``kind``,
        ``center_mm`` (3,), ``radii_mm`` (3,)), e.g. :class:`planning.scene.AnalyticScene`,
        or with ``surfaces`` carrying ``name``, ``kind``, ``vertices_mm`` (V, 3) and
        ``faces`` (F, 3); and ``port_mm`` (3,). ``boundary_mesh``: the joint-space boundary
        from :func:`planning.cspace.map_boundary` (``q_rad`` (M, 3), ``triangles`` (T, 3),
        ``primitive`` (M,)).
        """
        with self._lock:
            if not self.enabled:
                return
            try:
                self._log_scene(scene, boundary_mesh)
            except Exception as exc:
                self._fail("log_scene", exc)

    def _log_scene(self, scene: Any, boundary_mesh: BoundaryMesh | None) -> None:
        names: list[str] = []
        primitives = getattr(scene, "primitives", None)
        surfaces = getattr(scene, "surfaces", None)
        if primitives is not None:
            for i, p in enumerate(primitives):
                name = _safe_name(str(getattr(p, "name", f"surface_{i}")))
                verts, tri, normals = ellipsoid_mesh(p.center_mm, p.radii_mm)
                rgba = _CAVITY_RGBA if getattr(p, "kind", "") == "cavity" else _ORGAN_RGBA
                self._log(
                    f"patient/scene/{name}",
                    rr.Mesh3D(
                        vertex_positions=verts,
                        triangle_indices=tri,
                        vertex_normals=normals,
                        albedo_factor=rgba,
                    ),
                    static=True,
                )
                names.append(name)
        elif surfaces is not None:
            for i, s in enumerate(surfaces):
                name = _safe_name(str(getattr(s, "name", f"surface_{i}")))
                rgba = _CAVITY_RGBA if getattr(s, "kind", "") == "cavity" else _ORGAN_RGBA
                self._log(
                    f"patient/scene/{name}",
                    rr.Mesh3D(
                        vertex_positions=np.asarray(s.vertices_mm, dtype=np.float64),
                        triangle_indices=np.asarray(s.faces, dtype=np.int_),
                        albedo_factor=rgba,
                    ),
                    static=True,
                )
                names.append(name)
        else:
            raise TypeError(
                f"scene {type(scene).__name__} has neither primitives nor surfaces to draw"
            )
        port = np.asarray(scene.port_mm, dtype=np.float64).reshape(1, 3)
        self._log(
            "patient/scene/port",
            rr.Points3D(port, radii=3.0, colors=(255, 255, 255), labels=["port"]),
            static=True,
        )
        if boundary_mesh is not None:
            self._log_boundary(boundary_mesh)

    def _log_boundary(self, mesh: BoundaryMesh) -> None:
        q = np.asarray(mesh.q_rad, dtype=np.float64)
        prim = np.asarray(mesh.primitive, dtype=np.int_)
        colors = _SURFACE_PALETTE[prim % len(_SURFACE_PALETTE)]
        self._log(
            "joint_space/boundary",
            rr.Mesh3D(
                vertex_positions=q,
                triangle_indices=np.asarray(mesh.triangles, dtype=np.int_),
                vertex_colors=colors,
            ),
            static=True,
        )
        self._log(
            "joint_space/boundary/points",
            rr.Points3D(q, radii=0.004, colors=colors, class_ids=prim),
            static=True,
        )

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
        ``edges`` (E, 2) node indices.
        """
        with self._lock:
            if not self.enabled:
                return
            try:
                if space not in ("joint", "position"):
                    raise ValueError(f"roadmap space {space!r}: expected 'joint' or 'position'")
                seg = _segments(nodes, edges)
                root = "joint_space" if space == "joint" else "patient"
                radius = 0.001 if space == "joint" else 0.3
                self._log(
                    f"{root}/roadmap",
                    rr.LineStrips3D(seg.astype(np.float32), radii=radius, colors=_ROADMAP_RGBA),
                    static=True,
                )
                self._log(
                    f"{root}/roadmap/nodes",
                    rr.Points3D(np.asarray(nodes, dtype=np.float64), radii=2.5 * radius),
                    static=True,
                )
            except Exception as exc:
                self._fail("log_roadmap", exc)

    def log_plan(self, plan: PlanResult) -> None:
        """A plan in both spaces, static: the tip and wrist paths (M, 3) mm in the patient
        frame, the q1..q3 path (M, 3) rad with its Dijkstra nodes and spline knots in joint
        space, and the status and reason as text. A failed plan logs only its status.
        """
        with self._lock:
            if not self.enabled:
                return
            try:
                level = rr.TextLogLevel.INFO if plan.ok else rr.TextLogLevel.WARN
                text = f"{plan.planner} planner: {plan.status.name}: {plan.reason}"
                self._log("plan/status", rr.TextLog(text, level=level), static=True)
                if plan.q_rad.shape[0] == 0:
                    return
                self._log(
                    "patient/plan/tip_path",
                    rr.LineStrips3D([plan.tip_mm], radii=1.0, colors=_TIP_RGBA),
                    static=True,
                )
                self._log(
                    "patient/plan/wrist_path",
                    rr.LineStrips3D([plan.wrist_mm], radii=1.0, colors=_WRIST_RGBA),
                    static=True,
                )
                self._log(
                    "joint_space/plan/path",
                    rr.LineStrips3D([plan.q_rad[:, :3]], radii=0.003, colors=_TIP_RGBA),
                    static=True,
                )
                if plan.nodes_q_rad.shape[0]:
                    self._log(
                        "joint_space/plan/nodes",
                        rr.Points3D(plan.nodes_q_rad, radii=0.008, colors=(255, 255, 0)),
                        static=True,
                    )
                if plan.knots_q_rad.shape[0]:
                    self._log(
                        "joint_space/plan/knots",
                        rr.Points3D(plan.knots_q_rad, radii=0.006, colors=(255, 0, 255)),
                        static=True,
                    )
            except Exception as exc:
                self._fail("log_plan", exc)

    # ------------------------------------------------------------ time series
    def log_trajectory(
        self,
        t_s: ArrayLike,
        q_rad: ArrayLike,
        qd_rad_s: ArrayLike,
        qdd_rad_s2: ArrayLike,
        *,
        entity: str = "trajectory",
    ) -> None:
        """The timed trajectory as columns on ``op_time``: ``t_s`` (K,) seconds from the
        operation start; ``q_rad`` (K, 5) rad, ``qd_rad_s`` (K, 5) rad/s, ``qdd_rad_s2``
        (K, 5) rad/s^2, all five joints. ``entity``: where (a resumed segment's trajectory
        goes under ``trajectory/segment_<n>``, beside the plan's).
        """
        with self._lock:
            if not self.enabled:
                return
            try:
                t = np.asarray(t_s, dtype=np.float64).reshape(-1)
                k = t.shape[0]
                cols = {
                    f"{entity}/q_rad": _joint_rows("q_rad", q_rad, k),
                    f"{entity}/qd_rad_s": _joint_rows("qd_rad_s", qd_rad_s, k),
                    f"{entity}/qdd_rad_s2": _joint_rows("qdd_rad_s2", qdd_rad_s2, k),
                }
                if k == 0:
                    return
                self._extend_range(float(t.min()), float(t.max()))
                time_col = rr.TimeColumn(TIMELINE, duration=t)
                assert self._stream is not None
                for path, values in cols.items():
                    self._stream.send_columns(
                        path,
                        indexes=[time_col],
                        columns=rr.Scalars.columns(scalars=values),
                        strict=self.strict,
                    )
            except Exception as exc:
                self._fail("log_trajectory", exc)

    def log_cycle(
        self,
        t_s: float,
        setpoint_q_rad: ArrayLike,
        measured_q_rad: ArrayLike,
        pivot_error_mm: float,
        clearance_mm: float,
    ) -> None:
        """One control cycle, buffered (flushed every ``cycle_flush_every`` calls and by
        :meth:`flush`): ``t_s`` seconds from the operation start, ``setpoint_q_rad`` and
        ``measured_q_rad`` (5,) rad, ``pivot_error_mm`` the shaft's distance from the port
        (mm), ``clearance_mm`` the tip's minimum clearance to the scene (mm, signed).

        Costs about a microsecond (numpy row copies). A full buffer is not sent in one go:
        the next :data:`_FLUSH_STEPS` calls each send one piece of it (one ``send_columns``,
        0.1-0.5 ms), so no single call of a 500 Hz loop pays the whole flush (1-2 ms).
        """
        with self._lock:
            if self._stream is None or self._closed:
                return
            b = self._bufs[self._active]
            if b.n == b.capacity:  # only with tiny buffers: the last flush is still pending
                self._start_flush()
                b = self._bufs[self._active]
            try:
                i = b.n
                b.t_s[i] = t_s
                b.setpoint_q_rad[i] = setpoint_q_rad
                b.measured_q_rad[i] = measured_q_rad
                b.pivot_error_mm[i] = pivot_error_mm
                b.clearance_mm[i] = clearance_mm
                b.n = i + 1
            except Exception as exc:
                self._fail("log_cycle", exc)
                return
            if self._pending is not None:
                self._flush_step()
            elif b.n == b.capacity:
                self._start_flush()

    def _start_flush(self) -> None:
        """Hand the active buffer to the incremental flush and switch to the other one."""
        while self._pending is not None:  # only if the buffers are tiny
            self._flush_step()
        self._pending = self._bufs[self._active]
        self._pending_step = 0
        self._active = 1 - self._active

    def _flush_step(self) -> None:
        """One piece of the pending flush: the time column, then one entity per call."""
        b = self._pending
        assert b is not None and self._stream is not None
        step = self._pending_step
        try:
            n = b.n
            if step == 0:
                t = b.t_s[:n].copy()
                self._pending_time = rr.TimeColumn(TIMELINE, duration=t)
                self.n_cycles += n
                self._extend_range(float(t.min()), float(t.max()))
            else:
                entity, values = b.column(step - 1)
                self._stream.send_columns(
                    entity,
                    indexes=[self._pending_time],
                    columns=rr.Scalars.columns(scalars=values),
                    strict=self.strict,
                )
        except Exception as exc:
            self._finish_pending()
            self._fail("flush", exc)
            return
        self._pending_step = step + 1
        if self._pending_step == _FLUSH_STEPS:
            self._finish_pending()

    def _finish_pending(self) -> None:
        if self._pending is not None:
            self._pending.n = 0
        self._pending = None
        self._pending_time = None

    def _flush_cycles(self) -> None:
        """Send every buffered cycle now (the pending batch, then the active one)."""
        if self._bufs[self._active].n:
            self._start_flush()
        while self._pending is not None:
            self._flush_step()

    def _extend_range(self, lo: float, hi: float) -> None:
        if self.t_range_s is None:
            self.t_range_s = (lo, hi)
        else:
            self.t_range_s = (min(self.t_range_s[0], lo), max(self.t_range_s[1], hi))

    # ------------------------------------------------------------ events
    def log_safety_event(self, t_s: float, text: str, level: str = "WARN") -> None:
        """A safety event at ``t_s`` seconds from the operation start, as a TextLog under
        ``events/safety``. ``level``: ``TRACE``, ``DEBUG``, ``INFO``, ``WARN``, ``ERROR`` or
        ``CRITICAL`` (case-insensitive; ``WARNING`` means ``WARN``).
        """
        self._event("log_safety_event", "events/safety", t_s, text, level)

    def log_operating_state(self, t_s: float, state: str, reason: str) -> None:
        """An operating-state change at ``t_s`` seconds from the operation start, as a
        TextLog ``"<state>: <reason>"`` under ``events/operating_state``.
        """
        self._event("log_operating_state", "events/operating_state", t_s, f"{state}: {reason}")

    def _event(self, kind: str, entity: str, t_s: float, text: str, level: str = "INFO") -> None:
        with self._lock:
            if not self.enabled:
                return
            try:
                lvl = str(level).upper()
                lvl = "WARN" if lvl == "WARNING" else lvl
                assert self._stream is not None
                self._stream.set_time(TIMELINE, duration=float(t_s))
                self._extend_range(float(t_s), float(t_s))
                self._log(entity, rr.TextLog(str(text), level=lvl))
            except Exception as exc:
                self._fail(kind, exc)

    # ------------------------------------------------------------ lifecycle
    def flush(self) -> None:
        """Send buffered cycles and hand everything to the file writer (no fsync)."""
        with self._lock:
            if not self.enabled:
                return
            self._flush_cycles()
            try:
                assert self._stream is not None
                self._stream.flush(timeout_sec=10.0)
            except Exception as exc:
                self._fail("flush", exc)

    def close(self) -> None:
        """Flush and finish the file (its footer is written); idempotent.

        The recorder keeps its (disconnected) stream until it is itself dropped: dropping a
        ``RecordingStream`` runs rerun's native teardown with the GIL held (seen at 25-45 ms
        in the service), so an owner with a real-time thread chooses when that happens."""
        with self._lock:
            if self._closed:
                return
            if self._stream is not None:
                self.flush()
                try:
                    self._stream.disconnect()
                except Exception as exc:
                    self._fail("close", exc)
            self._closed = True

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


_CYCLE_ENTITIES = (
    "cycle/setpoint_q_rad",
    "cycle/measured_q_rad",
    "cycle/tracking_error_rad",
    "cycle/pivot_error_mm",
    "cycle/clearance_mm",
)
_FLUSH_STEPS = 1 + len(_CYCLE_ENTITIES)
"""Calls an incremental cycle flush takes: the time column, then one per entity."""


class _CycleBuffer:
    """Preallocated rows of :meth:`OperationRecorder.log_cycle` (``n`` of ``capacity`` used)."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.n = 0
        self.t_s = np.zeros(capacity)
        self.setpoint_q_rad = np.zeros((capacity, 5))
        self.measured_q_rad = np.zeros((capacity, 5))
        self.pivot_error_mm = np.zeros(capacity)
        self.clearance_mm = np.zeros(capacity)

    def column(self, k: int) -> tuple[str, FloatArray]:
        """Entity ``k`` of :data:`_CYCLE_ENTITIES` and a copy of its values (rerun may keep
        a reference to the array it is given, and the buffer is reused).
        """
        n = self.n
        sp, meas = self.setpoint_q_rad[:n], self.measured_q_rad[:n]
        values = (
            sp,
            meas,
            meas - sp,
            self.pivot_error_mm[:n],
            self.clearance_mm[:n],
        )[k]
        return _CYCLE_ENTITIES[k], np.array(values, dtype=np.float64, copy=True)


def _safe_name(text: str) -> str:
    return _SAFE_NAME.sub("_", text).strip("._") or "op"


def _reserve_path(out_dir: Path, operation_id: str) -> Path:
    """Create ``out_dir`` and an empty, never-before-used ``.rrd`` file in it (``O_EXCL``)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S.%fZ")
    stem = f"{stamp}-{_safe_name(operation_id)}"
    for k in range(10_000):
        path = out_dir / (f"{stem}.rrd" if k == 0 else f"{stem}-{k}.rrd")
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o644)
        except FileExistsError:
            continue
        os.close(fd)
        return path
    raise FileExistsError(f"{out_dir}: no free recording name for {stem}")


# --------------------------------------------------------------------------- checking
class RecordingStatus(enum.Enum):
    """Outcome of :func:`check_recording`."""

    OK = "ok"
    """Loads, footer present (the recorder was closed)."""
    NO_FOOTER = "no_footer"
    """Loads, but the footer is missing: the writer died or was never closed (tail lost)."""
    UNREADABLE = "unreadable"
    """Not a loadable .rrd file."""
    MISSING = "missing"
    """No such file."""
    TOOL_ERROR = "tool_error"
    """The ``rerun`` CLI could not be run (not found, timed out)."""


@dataclass(frozen=True)
class RecordingSummary:
    """What ``rerun rrd verify`` and ``rerun rrd stats`` say about a recording.

    ``entity_paths`` (without the leading ``/``, rerun's ``__properties`` excluded),
    ``chunks_per_entity``, ``timelines`` (e.g. ``op_time``, ``log_time``), ``components``
    (``Archetype:field``) come from ``rrd stats``; ``n_chunks``, ``n_rows``, ``n_static``
    from its overview. ``size_bytes`` is the file size.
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
    timelines: tuple[str, ...] = ()
    components: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        """True when the file loads and is complete."""
        return self.status is RecordingStatus.OK

    @property
    def readable(self) -> bool:
        """True when the file loads, complete or not."""
        return self.status in (RecordingStatus.OK, RecordingStatus.NO_FOOTER)


def rerun_cli() -> list[str]:
    """The command that runs the ``rerun`` CLI of this interpreter's rerun-sdk: the
    ``rerun`` script next to ``sys.executable`` if present, else ``python -m rerun_cli``.
    """
    exe = Path(sys.executable).parent / "rerun"
    if exe.is_file() and os.access(exe, os.X_OK):
        return [str(exe)]
    return [sys.executable, "-m", "rerun_cli"]


def _run(args: Sequence[str], timeout_s: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*rerun_cli(), *args],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        check=False,
        stdin=subprocess.DEVNULL,
    )


_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_VERIFIED_ONE = "1 file verified without error"


def _last_error_line(text: str) -> str:
    lines = [ln.strip() for ln in _ANSI.sub("", text).splitlines() if ln.strip()]
    for ln in reversed(lines):
        if "rror" in ln or "issing" in ln:
            return ln
    return lines[-1] if lines else "no output"


def parse_stats(text: str) -> dict[str, dict[str, str]]:
    """``rerun rrd stats`` output as ``{section: {key: value}}``.

    The format (rerun 0.41): a section title line, a line of dashes, then ``key = value`` or
    ``key: value`` lines, then a blank line.
    """
    sections: dict[str, dict[str, str]] = {}
    lines = _ANSI.sub("", text).splitlines()
    current: dict[str, str] | None = None
    for i, raw in enumerate(lines):
        line = raw.rstrip()
        nxt = lines[i + 1].strip() if i + 1 < len(lines) else ""
        if line and nxt and set(nxt) == {"-"}:
            current = sections.setdefault(line.strip(), {})
            continue
        if current is None or not line.strip() or set(line.strip()) == {"-"}:
            continue
        for sep in (" = ", ": "):
            if sep in line:
                key, value = line.split(sep, 1)
                current[key.strip()] = value.strip()
                break
    return sections


_LEADING_INT = re.compile(r"^\s*(\d[\d\s,_]*)")


def parse_count(text: str | None) -> int:
    """The leading integer of a stats value; rerun 0.41 groups digits with a thin space
    (U+2009: ``5\u2009930``).
    """
    m = _LEADING_INT.match(text or "")
    return int(re.sub(r"\D", "", m.group(1))) if m else 0


def check_recording(
    path: str | os.PathLike[str], *, timeout_s: float = CLI_TIMEOUT_S
) -> RecordingSummary:
    """Check an ``.rrd`` file with this SDK's ``rerun`` CLI (``rrd verify``, then
    ``rrd stats``), each a subprocess with ``timeout_s``. Never raises for a bad file: the
    :class:`RecordingSummary` status and reason say what is wrong.
    """
    p = Path(path)
    if not p.is_file():
        return RecordingSummary(RecordingStatus.MISSING, f"{p}: no such file", p)
    size = p.stat().st_size
    try:
        verify = _run(["rrd", "verify", str(p)], timeout_s)
        status = RecordingStatus.OK
        reason = "verified: loads and has its footer"
        out = verify.stdout + verify.stderr
        if verify.returncode != 0 or _VERIFIED_ONE not in out:
            lenient = _run(["rrd", "verify", "--check-footers", "false", str(p)], timeout_s)
            lenient_out = lenient.stdout + lenient.stderr
            if lenient.returncode == 0 and _VERIFIED_ONE in lenient_out:
                status = RecordingStatus.NO_FOOTER
                reason = (
                    f"loads but {_last_error_line(out)}: the writer was not closed "
                    "(killed?) and the tail may be lost"
                )
            else:
                why = _last_error_line(lenient_out)
                if "0 files verified" in why or size == 0:
                    why = "not an .rrd recording" + (" (empty file)" if size == 0 else "")
                return RecordingSummary(
                    RecordingStatus.UNREADABLE, f"{p}: {why}", p, size_bytes=size
                )
        stats = _run(["rrd", "stats", str(p)], timeout_s)
    except (OSError, subprocess.SubprocessError) as exc:
        return RecordingSummary(
            RecordingStatus.TOOL_ERROR,
            f"rerun CLI {' '.join(rerun_cli())}: {type(exc).__name__}: {exc}",
            p,
            size_bytes=size,
        )
    sec = parse_stats(stats.stdout)
    overview = sec.get("Overview", {})
    per_entity = {
        k.lstrip("/"): parse_count(v)
        for k, v in sec.get("Num chunks per entity", {}).items()
        if not k.lstrip("/").startswith("__")
    }
    return RecordingSummary(
        status,
        reason if stats.returncode == 0 else f"{reason}; rrd stats failed",
        p,
        size_bytes=size,
        n_chunks=parse_count(overview.get("num_chunks")),
        n_rows=parse_count(overview.get("num_rows")),
        n_static=parse_count(overview.get("num_static")),
        entity_paths=tuple(sorted(per_entity)),
        chunks_per_entity=per_entity,
        timelines=tuple(sorted(sec.get("Num chunks per index", {}))),
        components=tuple(sorted(sec.get("Num chunks per component", {}))),
    )


def open_viewer(path: str | os.PathLike[str]) -> subprocess.Popen[bytes]:
    """Start the rerun viewer on a recording (``rerun <path>``) and return its process.
    Raises FileNotFoundError if the recording does not exist.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"recording {p}: no such file")
    return subprocess.Popen([*rerun_cli(), str(p)], stdin=subprocess.DEVNULL)
