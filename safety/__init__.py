"""Safety monitor: pivot (trocar) error, organ distance, limits and watchdogs; pure checks with
time passed in.

Modules: ``config`` (:class:`SafetyLimits`), ``events`` (:class:`SafetyEvent`, :class:`Check`,
:class:`Severity`, the SOFT/HARD table), ``geometry`` (the monitor's own forward kinematics and
Euclidean clearance), ``checks`` (:func:`preflight`, :func:`check_setpoint`,
:func:`check_measured`), ``monitor`` (:class:`SafetyMonitor`, the latched state machine),
``stop_ramp`` (:func:`controlled_stop`, the controlled-stop ramp along the path).
"""

from safety.checks import PreflightReport, at_rest, check_measured, check_setpoint, preflight
from safety.config import SafetyLimits
from safety.events import SEVERITY_TABLE, Check, SafetyEvent, Severity
from safety.monitor import Action, MonitorInputs, MonitorState, ResetResult, SafetyMonitor, Verdict
from safety.stop_ramp import RampStatus, StopRamp, controlled_stop, controlled_stop_ramp

__all__ = [
    "SEVERITY_TABLE",
    "Action",
    "Check",
    "MonitorInputs",
    "MonitorState",
    "PreflightReport",
    "RampStatus",
    "ResetResult",
    "SafetyEvent",
    "SafetyLimits",
    "SafetyMonitor",
    "Severity",
    "StopRamp",
    "Verdict",
    "at_rest",
    "check_measured",
    "check_setpoint",
    "controlled_stop",
    "controlled_stop_ramp",
    "preflight",
]
