"""The safety monitor's limits: one validated model, every default documented.

All magic numbers of ``safety/`` live here. Lengths mm, angles rad, times s. The values are
the monitor's own, independent of the planner's margins (``PlannerParams.margin_mm``) and the
timing layer's tolerances: the monitor checks what is about to be commanded, and what the
arm actually does, against these.

Where a CiA 402 object plays the same role in the drive, it is named; the drive's own
setting is a second, independent layer (``drivers.canopen_driver.CanopenConfig``).
"""

from __future__ import annotations

import math

from pydantic import BaseModel, ConfigDict, Field, model_validator

CONTROL_RATE_HZ = 250.0
"""The control rate, Hz: one CiA 402 cyclic-synchronous-position cycle (one SYNC) per
period. The one home of the default: ``saroa run --rate``, ``[service] rate_hz``, the
control process and the benchmarks take it from here."""
CONTROL_PERIOD_S = 1.0 / CONTROL_RATE_HZ
"""The control period, s (4 ms): ``1 / CONTROL_RATE_HZ``."""
TIP_SPEED_MAX_MM_S = 20.0
"""The forceps tip-speed limit inside the body, mm/s: the one home of the default (timing,
the monitor, ``saroa run``, the service's settings)."""


class SafetyLimits(BaseModel):
    """Thresholds of every safety check. Frozen; inconsistent values raise ``ValueError``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    control_period_s: float = Field(
        CONTROL_PERIOD_S,
        gt=0,
        description="Nominal control (SYNC) period, s; the time-based limits below are "
        "multiples of it by default.",
    )

    # --- geometry ---------------------------------------------------------------------
    organ_clearance_hard_mm: float = Field(
        2.0,
        ge=0,
        description="Hard limit on the Euclidean clearance of tip and shaft to any organ and "
        "of the tip to the cavity wall, mm. Below it a setpoint is never sent and the arm "
        "quick-stops.",
    )
    organ_clearance_warning_mm: float = Field(
        5.0,
        ge=0,
        description="Warning band, mm: the paper's sigma_x (the clearance the planner's "
        "metric is built to keep). Below it: WARNING, motion continues.",
    )
    pivot_error_hard_mm: float = Field(
        2.0,
        gt=0,
        description="Hard limit on the distance from the trocar port to the forceps axis, "
        "mm. The port tissue (abdominal wall, about 10-12 mm trocar) tolerates little "
        "lateral motion: a 2 mm lateral displacement already loads the incision, and a "
        "drifting pivot also moves the shaft off the path the clearance was checked on.",
    )
    pivot_error_warning_mm: float = Field(
        1.0,
        gt=0,
        description="Pivot error warning, mm: by construction the planned pivot error is "
        "below 1e-5 mm, so 1 mm measured means calibration drift or a lagging wrist.",
    )

    realign_pivot_error_max_mm: float = Field(
        10.0,
        gt=0,
        description="A realignment move (``recover``) is refused when the measured pivot "
        "error is larger than this, mm: the shaft is that far off the port (a 10-12 mm "
        "trocar), and staff must withdraw and re-dock the instrument by hand.",
    )
    realign_pivot_slack_mm: float = Field(
        0.25,
        gt=0,
        description="While a realignment runs, the pivot limit is its starting error plus "
        "this, mm (encoder quantisation and lag as it starts); above it, HARD.",
    )

    # --- joints -----------------------------------------------------------------------
    joint_limit_tolerance_rad: float = Field(
        1e-6,
        ge=0,
        description="Tolerance on the position limits for planned and commanded positions, "
        "rad (numerical only; below encoder resolution).",
    )
    measured_joint_limit_tolerance_rad: float = Field(
        0.005,
        ge=0,
        description="Tolerance on the position limits for measured positions, rad: encoder "
        "quantisation and the drive's position loop overshoot at a limit.",
    )
    rate_tolerance: float = Field(
        0.01,
        ge=0,
        lt=1,
        description="Relative tolerance on planned and commanded velocity, acceleration and "
        "tip-speed limits (finite differences of samples vs. the continuous limits).",
    )
    measured_velocity_tolerance: float = Field(
        0.2,
        ge=0,
        description="Relative tolerance on measured joint velocities (finite differences of "
        "encoder samples are noisy).",
    )
    tip_speed_max_mm_s: float = Field(
        TIP_SPEED_MAX_MM_S,
        gt=0,
        description="Forceps tip speed limit, mm/s; matches planning.timing's default. "
        "Pass the value the trajectory was timed with.",
    )
    start_state_tolerance_rad: float = Field(
        0.01,
        gt=0,
        description="Per joint, |trajectory start - measured position| at most this, rad "
        "(MoveIt's allowed_start_tolerance).",
    )
    rest_velocity_rad_s: float = Field(
        1e-3,
        gt=0,
        description="A joint is at rest below this speed, rad/s (trajectory ends, at_rest).",
    )

    # --- following error (drive: 0x6065 window, 0x6066 timeout) ------------------------
    following_error_window_rad: float = Field(
        0.02,
        gt=0,
        description="|measured - commanded| per joint above this is a following error, rad "
        "(host-side mirror of 0x6065 following error window).",
    )
    following_error_timeout_s: float = Field(
        3 * CONTROL_PERIOD_S,
        ge=0,
        description="A following error lasting this long trips HARD, s (0x6066 following "
        "error time out). The CSP lag is 1-2 periods, about 1e-3 rad at full speed.",
    )
    following_error_hard_rad: float = Field(
        0.1,
        gt=0,
        description="A following error this large trips HARD at once, rad (5 windows).",
    )

    # --- communication and timing ------------------------------------------------------
    feedback_age_max_s: float = Field(
        3 * CONTROL_PERIOD_S,
        gt=0,
        description="Feedback watchdog: a joint's last position sample older than this is "
        "HARD, s (3 control periods).",
    )
    heartbeat_age_max_s: float = Field(
        0.2,
        gt=0,
        description="A drive's heartbeat older than this is lost, s (4 x the drives' 50 ms "
        "producer time, 0x1017); the driver's own heartbeat_lost flag counts too.",
    )
    deadline_warning_s: float = Field(
        CONTROL_PERIOD_S,
        ge=0,
        description="A cycle later than this is a WARNING, s (one period).",
    )
    deadline_overrun_max_s: float = Field(
        2 * CONTROL_PERIOD_S,
        gt=0,
        description="A cycle later than this is SOFT (controlled stop), s (two periods: a "
        "setpoint missed twice in a row). Later than feedback_age_max_s is HARD.",
    )
    require_operation_enabled: bool = Field(
        True,
        description="A drive not in OPERATION ENABLED is a DRIVE_FAULT (so the monitor can "
        "only be reset once the drives hold position, enabled).",
    )

    @model_validator(mode="after")
    def _consistent(self) -> SafetyLimits:
        for name, value in self:
            if isinstance(value, float) and not math.isfinite(value):
                raise ValueError(f"{name} = {value} must be finite")
        if self.organ_clearance_warning_mm < self.organ_clearance_hard_mm:
            raise ValueError(
                f"organ_clearance_warning_mm = {self.organ_clearance_warning_mm} mm must be >= "
                f"organ_clearance_hard_mm = {self.organ_clearance_hard_mm} mm (the warning "
                "band lies outside the hard limit)"
            )
        if self.pivot_error_warning_mm > self.pivot_error_hard_mm:
            raise ValueError(
                f"pivot_error_warning_mm = {self.pivot_error_warning_mm} mm must be <= "
                f"pivot_error_hard_mm = {self.pivot_error_hard_mm} mm"
            )
        if self.realign_pivot_error_max_mm < self.pivot_error_hard_mm:
            raise ValueError(
                f"realign_pivot_error_max_mm = {self.realign_pivot_error_max_mm} mm must be >= "
                f"pivot_error_hard_mm = {self.pivot_error_hard_mm} mm"
            )
        if self.following_error_hard_rad < self.following_error_window_rad:
            raise ValueError(
                f"following_error_hard_rad = {self.following_error_hard_rad} rad must be >= "
                f"following_error_window_rad = {self.following_error_window_rad} rad"
            )
        if self.deadline_overrun_max_s < self.deadline_warning_s:
            raise ValueError(
                f"deadline_overrun_max_s = {self.deadline_overrun_max_s} s must be >= "
                f"deadline_warning_s = {self.deadline_warning_s} s"
            )
        if self.feedback_age_max_s < self.control_period_s:
            raise ValueError(
                f"feedback_age_max_s = {self.feedback_age_max_s} s must be >= "
                f"control_period_s = {self.control_period_s} s (feedback arrives once per "
                "period)"
            )
        return self


#: The driver's feedback watchdog by default, s (``CanopenConfig.feedback_timeout_s``,
#: ``[bus] feedback_timeout_s``).
DRIVER_FEEDBACK_TIMEOUT_S = 0.05


def production_limits(
    control_period_s: float = CONTROL_PERIOD_S,
    tip_speed_max_mm_s: float = TIP_SPEED_MAX_MM_S,
    driver_feedback_timeout_s: float = DRIVER_FEEDBACK_TIMEOUT_S,
) -> SafetyLimits:
    """The limits the product runs under at a control period: the one home of the timing
    limits (the streaming loop, the service's preflight and the control process all use it).

    They count control periods, with a floor in ms (CODE_STYLE): a Python loop on a shared
    2-core machine stalls for 2-7 ms now and then (FIELD-NOTES), so the feedback watchdog is
    6 periods but at least 40 ms, a cycle is SOFT-late past 4 periods (at least 30 ms) and a
    warning past 2 periods. The driver's own watchdog (50 ms) and the drives' SYNC-loss
    (50 ms) and host-heartbeat (0x1016, 250 ms) reactions stand behind these. A following
    error must last 3 periods (at least 12 ms, as at 250 Hz) before it trips: at 50 Hz a
    fixed 12 ms is less than one period, and any two consecutive samples beyond the window
    would trip HARD.

    ``driver_feedback_timeout_s``: the driver's watchdog behind the monitor's. A deployment
    that widens it (a slow test guest: ``[bus] feedback_timeout_s``) widens the monitor's
    feedback limit with it to 80 % of it, so the monitor still trips first, with its own
    reason; at the default 50 ms that is the 40 ms floor.
    """
    return SafetyLimits(
        control_period_s=control_period_s,
        tip_speed_max_mm_s=tip_speed_max_mm_s,
        following_error_timeout_s=max(3 * control_period_s, 0.012),
        feedback_age_max_s=max(6 * control_period_s, 0.040, 0.8 * driver_feedback_timeout_s),
        deadline_warning_s=2 * control_period_s,
        deadline_overrun_max_s=max(4 * control_period_s, 0.030),
    )


def following_error_timeout_ms(control_period_s: float) -> int:
    """The drives' following-error timeout (0x6066), ms, in whole periods: 3 periods, at
    least 20 ms (the drives check it per SYNC step; 20 ms at 50 Hz would fault on the first
    step beyond the window). The host's mirror is ``production_limits``'
    ``following_error_timeout_s``."""
    return max(20, math.ceil(3.0 * control_period_s * 1000.0))
