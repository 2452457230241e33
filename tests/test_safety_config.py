"""SafetyLimits: documented defaults, and inconsistent values refused with a clear message."""

from __future__ import annotations

import math

import pytest
from pydantic import ValidationError

from safety.config import (
    CONTROL_PERIOD_S,
    DRIVER_FEEDBACK_TIMEOUT_S,
    SafetyLimits,
    production_limits,
)


def test_defaults_are_the_documented_values() -> None:
    lim = SafetyLimits()
    assert lim.organ_clearance_hard_mm == 2.0
    assert lim.organ_clearance_warning_mm == 5.0  # the paper's sigma_x
    assert lim.pivot_error_hard_mm == 2.0
    assert lim.pivot_error_warning_mm == 1.0
    assert lim.start_state_tolerance_rad == 0.01  # MoveIt's allowed_start_tolerance
    assert lim.following_error_window_rad == 0.02
    assert lim.following_error_timeout_s == pytest.approx(3 * CONTROL_PERIOD_S)
    assert lim.feedback_age_max_s == pytest.approx(3 * CONTROL_PERIOD_S)
    assert lim.deadline_overrun_max_s == pytest.approx(2 * CONTROL_PERIOD_S)
    assert lim.tip_speed_max_mm_s == 20.0  # planning.timing's default
    assert lim.require_operation_enabled is True


def test_the_production_feedback_limit_stays_inside_the_drivers_watchdog() -> None:
    """6 periods, at least 40 ms; a widened driver watchdog (a slow test guest) widens it
    to 80 % of the watchdog, so the monitor still trips before the driver does."""
    assert production_limits().feedback_age_max_s == pytest.approx(0.040)
    assert production_limits(0.02).feedback_age_max_s == pytest.approx(0.12)  # 50 Hz
    for watchdog_s in (DRIVER_FEEDBACK_TIMEOUT_S, 0.15, 0.5):
        lim = production_limits(driver_feedback_timeout_s=watchdog_s)
        assert lim.feedback_age_max_s < watchdog_s
        assert lim.feedback_age_max_s == pytest.approx(max(0.040, 0.8 * watchdog_s))
        # nothing else moves with it
        assert lim.deadline_overrun_max_s == production_limits().deadline_overrun_max_s


def test_tip_speed_default_matches_the_timing_layer_if_present() -> None:
    timing = pytest.importorskip("planning.timing")
    assert SafetyLimits().tip_speed_max_mm_s == timing.TIP_SPEED_MAX_MM_S
    assert SafetyLimits().control_period_s == timing.CONTROL_PERIOD_S


def test_every_limit_is_documented() -> None:
    for name, info in SafetyLimits.model_fields.items():
        assert info.description and len(info.description) > 20, name


def test_frozen_and_closed() -> None:
    lim = SafetyLimits()
    with pytest.raises(ValidationError):
        lim.organ_clearance_hard_mm = 1.0  # type: ignore[misc]
    with pytest.raises(ValidationError, match="extra"):
        SafetyLimits(organ_clearance_mm=3.0)  # type: ignore[call-arg]


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (
            {"organ_clearance_warning_mm": 1.0},
            "organ_clearance_warning_mm = 1.0 mm must be >= organ_clearance_hard_mm = 2.0 mm",
        ),
        (
            {"pivot_error_warning_mm": 3.0},
            "pivot_error_warning_mm = 3.0 mm must be <= pivot_error_hard_mm = 2.0 mm",
        ),
        (
            {"following_error_hard_rad": 0.01},
            "following_error_hard_rad = 0.01 rad must be >= following_error_window_rad",
        ),
        ({"deadline_overrun_max_s": 0.002}, "deadline_overrun_max_s = 0.002 s must be >="),
        ({"feedback_age_max_s": 0.001}, "feedback_age_max_s = 0.001 s must be >= control_period"),
        ({"organ_clearance_hard_mm": -1.0}, "greater than or equal to 0"),
        ({"pivot_error_hard_mm": 0.0}, "greater than 0"),
        ({"tip_speed_max_mm_s": -20.0}, "greater than 0"),
        ({"start_state_tolerance_rad": -0.01}, "greater than 0"),
        ({"following_error_window_rad": -0.02}, "greater than 0"),
        ({"heartbeat_age_max_s": 0.0}, "greater than 0"),
        ({"rate_tolerance": 1.5}, "less than 1"),
        ({"pivot_error_hard_mm": math.inf}, "must be finite"),
        ({"organ_clearance_warning_mm": math.nan}, "greater than or equal to 0"),
    ],
)
def test_inconsistent_or_negative_values_raise_naming_the_quantity(
    kwargs: dict[str, float], message: str
) -> None:
    with pytest.raises(ValidationError, match=message.replace("(", r"\(")) as info:
        SafetyLimits(**kwargs)
    assert next(iter(kwargs)) in str(info.value)


def test_consistent_custom_values_are_kept() -> None:
    lim = SafetyLimits(organ_clearance_hard_mm=3.0, organ_clearance_warning_mm=3.0)
    assert (lim.organ_clearance_hard_mm, lim.organ_clearance_warning_mm) == (3.0, 3.0)
