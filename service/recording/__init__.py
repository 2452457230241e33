"""Rerun recordings of operations: best-effort telemetry beside the journal (the record of
truth, :mod:`service.journal`).

* :mod:`.recorder`: :class:`OperationRecorder` writes one ``.rrd`` per operation (the scene,
  the plan, the timed trajectory, every control cycle with the arm drawn from its measured
  joints, events) and says what became of it (:class:`RecordingReport`).
* :mod:`.layout`: entity paths, the two timelines and the blueprint every recording carries.
* :mod:`.arm`: the arm's links, forceps and pivot error from joints (pure).
* :mod:`.mesh`: icospheres, ellipsoid meshes and wireframes (pure).
* :mod:`.check`: reading a recording back with rerun's Python reader (does it load, is it
  complete, what does it hold).
* :mod:`.viewer`: the native viewer, or the web viewer served on loopback.
"""

from service.recording.arm import ArmPoses, arm_poses
from service.recording.check import (
    RecordingStatus,
    RecordingSummary,
    Series,
    check_recording,
    footer_state,
    read_events,
    read_series,
)
from service.recording.layout import (
    CYCLE_ENTITY,
    JOINT_NAMES,
    MONOTONIC_TIMELINE,
    TIMELINE,
    VIEW_NAMES,
    operation_blueprint,
)
from service.recording.mesh import ellipsoid_mesh, ellipsoid_wireframe, icosphere
from service.recording.recorder import (
    DEFAULT_CYCLE_FLUSH,
    MAX_ERROR_MESSAGES,
    OperationRecorder,
    RecordingReport,
    RecordingState,
)
from service.recording.viewer import WebViewer, open_viewer, rerun_cli, serve_web

__all__ = [
    "CYCLE_ENTITY",
    "DEFAULT_CYCLE_FLUSH",
    "JOINT_NAMES",
    "MAX_ERROR_MESSAGES",
    "MONOTONIC_TIMELINE",
    "TIMELINE",
    "VIEW_NAMES",
    "ArmPoses",
    "OperationRecorder",
    "RecordingReport",
    "RecordingState",
    "RecordingStatus",
    "RecordingSummary",
    "Series",
    "WebViewer",
    "arm_poses",
    "check_recording",
    "ellipsoid_mesh",
    "ellipsoid_wireframe",
    "footer_state",
    "icosphere",
    "open_viewer",
    "operation_blueprint",
    "read_events",
    "read_series",
    "rerun_cli",
    "serve_web",
]
