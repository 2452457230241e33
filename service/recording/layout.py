"""What a recording holds and how the viewer lays it out: entity paths, timelines and the
blueprint. One home for every name a reader (the viewer, :mod:`.check`, the demo's figure,
tests) depends on.

Timelines (both durations, seconds, on every temporal row):

* ``op_time`` (:data:`TIMELINE`): seconds since the operation started. The time panel
  starts on it.
* ``monotonic`` (:data:`MONOTONIC_TIMELINE`): the service's clock, ``time.monotonic()``
  seconds (CLOCK_MONOTONIC on Linux, shared by the service and the control process). A
  message's ``t_s`` (``state``, ``operation/<id>``, the journal's ``t_s``) is a point on this
  timeline: ``op_time = monotonic - started_s``.

Entities (patient frame: mm, z up, the cavity below the port; joint space: rad, axes
q1, q2, q3; time series in the unit their name says):

* ``patient/scene/<surface>``: the cavity wall as a wireframe (LineStrips3D), organs as
  meshes, ``patient/scene/port`` a point; static.
* ``patient/roadmap`` (position-space planner only), ``patient/plan/{tip_path, wrist_path,
  start, goal}``: static.
* Per control cycle (one row per cycle on both timelines): ``patient/forceps`` (wrist -> axis
  point nearest the port -> tip), ``patient/forceps/tip``, ``patient/tip_trail`` (shown from
  the start up to the time cursor), ``patient/pivot_error`` (port -> the axis),
  ``patient/arm/links`` (shoulder -> elbow -> forearm -> wrist), ``patient/arm/joints``;
  ``patient/arm/column`` is static.
* ``joint_space/{boundary, boundary/points, roadmap, plan/path, plan/nodes, plan/knots,
  limits}``: static; ``joint_space/measured`` and ``joint_space/trail``: per cycle.
* ``joints/q<k>`` (two series: the setpoint sent, NaN where none was, and the measured
  joint) and ``joints/q<k>/planned`` (the timed trajectory), rad, per joint. The joint
  limits are the box ``joint_space/limits`` (a joint's range would dwarf its motion in a
  plot).
* ``cycle/tracking_error_rad`` (measured - setpoint, five series), ``cycle/pivot_error_mm``
  with ``.../limits`` (two series: hard limit, warning), ``cycle/clearance_mm/<surface>``
  (exact, at most every :data:`CLEARANCE_PERIOD_S`), ``cycle/clearance_mm/monitor`` (the
  monitor's own value, every cycle it was within its warning band),
  ``cycle/clearance_mm/limits`` (hard limit, warning band). Limit lines get a row every
  :data:`LIMIT_PERIOD_S` and at the last cycle.
* ``trajectory/{q_rad, qd_rad_s, qdd_rad_s2}``: the timed trajectory, five series each.
* ``events/{safety, operating_state, phase, recording}`` and ``plan/status``: TextLog.
"""

from __future__ import annotations

from collections.abc import Sequence

import rerun as rr
import rerun.blueprint as rrb

__all__ = [
    "CLEARANCE_PERIOD_S",
    "CYCLE_ENTITY",
    "JOINT_NAMES",
    "LIMIT_PERIOD_S",
    "MONOTONIC_TIMELINE",
    "PHASE_NAMES",
    "TIMELINE",
    "VIEW_NAMES",
    "joint_entity",
    "operation_blueprint",
]

TIMELINE = "op_time"
"""The operation timeline: seconds since the operation started (a duration)."""
MONOTONIC_TIMELINE = "monotonic"
"""The service's clock, ``time.monotonic()`` seconds (a duration since the clock's zero)."""

JOINT_NAMES = ("q1", "q2", "q3", "q4", "q5")

CLEARANCE_PERIOD_S = 0.04
"""Exact clearance to every surface is computed for at most one cycle per this period
(25 Hz): an ellipsoid's exact shaft distance costs about 0.3-0.9 ms per cycle on the
development machine, too much for every cycle; the monitor's own in-band value is logged
every cycle besides."""

LIMIT_PERIOD_S = 1.0
"""Limit lines get a row at most every this many seconds (and at the last cycle): a line
needs two points, not one per cycle."""

CYCLE_ENTITY = "patient/forceps"
"""The per-cycle entity (one row per control cycle): the acceptance check counts its rows."""

PHASE_NAMES = {0: "none (quick stop)", 1: "trajectory", 2: "stop ramp", 3: "hold", 4: "idle"}
"""``kind`` codes of the control process's telemetry (``service.streamer.KIND_*``)."""

VIEW_NAMES = (
    "patient (mm)",
    "arm (mm)",
    "joint space q1-q3 (rad)",
    "pivot error (mm)",
    "clearance (mm)",
    *(f"{q} planned / setpoint / measured (rad)" for q in JOINT_NAMES),
    "tracking error (rad)",
    "events",
)
"""Every view of :func:`operation_blueprint`, in layout order (left to right, top to
bottom). The order is fixed: the blueprint is sent with every recording."""


def joint_entity(joint: str, series: str | None = None) -> str:
    """``joints/<joint>`` (two series: setpoint, measured) or ``joints/<joint>/<series>``
    (``planned``)."""
    return f"joints/{joint}" if series is None else f"joints/{joint}/{series}"


def _series_view(name: str, origin: str) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(
        origin=origin, name=name, plot_legend=rrb.PlotLegend(rrb.Corner2D.LeftTop)
    )


def operation_blueprint() -> rrb.Blueprint:
    """The viewer layout of an operation's recording (views named :data:`VIEW_NAMES`).

    Left: the patient view (cavity wireframe, organs, port, plan, start, goal, the forceps
    and the tip trail; the arm's links have their own view beside it so that the patient
    view frames the cavity), the whole arm, and joint space on its own (radians, never in a
    millimetre view); below them pivot error and clearance with their limit lines. Right:
    per joint the planned trajectory, the setpoints sent and the measured joint, the
    tracking error, and the events (safety, operating state, phases). The time panel starts
    on ``op_time``, paused, collapsed to its time bar. Hidden until toggled: the roadmaps,
    the joint-space boundary mesh (its points show) and the joint-limit box (it would set
    the joint-space view's scale).
    """
    trail_history = rrb.VisibleTimeRanges(
        timeline=TIMELINE,
        start=rrb.TimeRangeBoundary.infinite(),
        end=rrb.TimeRangeBoundary.cursor_relative(),
    )
    patient = rrb.Spatial3DView(
        origin="/patient",
        name=VIEW_NAMES[0],
        contents=["+ /patient/**", "- /patient/arm/**", "- /patient/roadmap/**"],
        overrides={"/patient/tip_trail": trail_history},
    )
    arm = rrb.Spatial3DView(
        origin="/patient",
        name=VIEW_NAMES[1],
        contents=["+ /patient/**", "- /patient/roadmap/**", "- /patient/tip_trail"],
    )
    joint_space = rrb.Spatial3DView(
        origin="/joint_space",
        name=VIEW_NAMES[2],
        overrides={
            "/joint_space/trail": trail_history,
            "/joint_space/boundary": rrb.EntityBehavior(visible=False),
            "/joint_space/roadmap": rrb.EntityBehavior(visible=False),
            "/joint_space/limits": rrb.EntityBehavior(visible=False),  # dwarfs the rest
        },
    )
    pivot = _series_view(VIEW_NAMES[3], "/cycle/pivot_error_mm")
    clearance = _series_view(VIEW_NAMES[4], "/cycle/clearance_mm")
    joints = [_series_view(VIEW_NAMES[5 + k], f"/joints/{q}") for k, q in enumerate(JOINT_NAMES)]
    tracking = _series_view(VIEW_NAMES[10], "/cycle/tracking_error_rad")
    events = rrb.TextLogView(origin="/events", name=VIEW_NAMES[11])
    layout = rrb.Horizontal(
        rrb.Vertical(
            rrb.Horizontal(patient, rrb.Vertical(arm, joint_space), column_shares=[3, 2]),
            rrb.Horizontal(pivot, clearance),
            row_shares=[5, 3],
        ),
        rrb.Vertical(
            rrb.Grid(*joints, tracking, grid_columns=2),
            events,
            row_shares=[4, 1],
        ),
        column_shares=[5, 4],
    )
    return rrb.Blueprint(
        layout,
        rrb.TimePanel(timeline=TIMELINE, play_state="paused", state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        auto_layout=False,
        auto_views=False,
    )


def series_style(names: Sequence[str], colors: Sequence[tuple[int, int, int]]) -> rr.SeriesLines:
    """Static styling of a multi-series Scalars entity."""
    return rr.SeriesLines(names=list(names), colors=list(colors))
