"""Path metrics: psi (paper Eq. ang), its averages and rates, joint ranges, clearances."""

from __future__ import annotations

import numpy as np

from planning.metrics import distance_to_polyline, path_metrics, psi_rad, resample_by_arc_length
from planning.scene import load_builtin_scene


def test_psi_is_the_angle_from_vertical() -> None:
    port = np.array([750.0, 0.0, -300.0])
    tips = port + np.array(
        [[0.0, 0.0, -50.0], [50.0, 0.0, -50.0], [0.0, -30.0, -30.0 * np.sqrt(3)]]
    )
    assert np.allclose(np.degrees(psi_rad(tips, port)), [0.0, 45.0, 30.0])


def test_metrics_on_an_arc_at_constant_psi() -> None:
    """A horizontal circle around the port axis: psi is constant, dpsi/ds is zero."""
    s = load_builtin_scene("bladder")
    t = np.linspace(0, np.pi / 2, 400)
    tips = s.port_mm + np.column_stack([60 * np.cos(t), 60 * np.sin(t), np.full_like(t, -60.0)])
    q = np.column_stack([t, 2 * t, np.zeros_like(t), -t, np.full_like(t, 0.3)])
    m = path_metrics(s, q, tips)
    assert np.isclose(m.psi_ave_deg, 45.0, atol=1e-3) and np.isclose(m.psi_max_deg, 45.0)
    # (the resampled chords sit a hair inside the circle: 1e-4 deg/mm of numerical rate)
    assert m.psi_rate_max_deg_per_mm < 1e-4 and m.psi_rate_rms_deg_per_mm < 1e-4
    assert np.allclose(m.joint_range_deg, [90.0, 180.0, 0.0, 90.0, 0.0])
    assert np.isclose(m.tip_path_length_mm, 60 * np.pi / 2, rtol=1e-4)
    # the bladder's top is 75 mm below the port; the arc passes at 60 mm depth, 60 mm out
    d_centre = np.hypot(60.0, 150.0 - 60.0)
    assert np.isclose(m.min_clearance_mm["bladder"], d_centre - 75.0, atol=0.5)


def test_metrics_on_a_radial_sweep_have_the_expected_rate() -> None:
    """Moving the tip horizontally at fixed depth d: dpsi/dx = d / (d^2 + x^2)."""
    s = load_builtin_scene("bladder")
    x = np.linspace(0.0, 80.0, 200)
    tips = s.port_mm + np.column_stack([x, np.zeros_like(x), np.full_like(x, -50.0)])
    m = path_metrics(s, np.zeros((200, 5)), tips, step_mm=0.1)
    assert np.isclose(m.psi_rate_max_deg_per_mm, np.degrees(1 / 50.0), rtol=1e-3)
    expect_ave = np.degrees(np.trapezoid(np.arctan(x / 50.0), x) / 80.0)
    assert np.isclose(m.psi_ave_deg, expect_ave, rtol=1e-4)


def test_resample_by_arc_length_is_uniform() -> None:
    pts = np.array([[0.0, 0, 0], [1.0, 0, 0], [1.0, 3.0, 0]])
    out, s = resample_by_arc_length(pts, 0.5)
    assert np.allclose(np.diff(s), 0.5)
    assert np.allclose(out[-1], [1, 3, 0]) and np.allclose(out[2], [1, 0, 0])


def test_distance_to_polyline_is_to_the_nearest_segment_point() -> None:
    poly = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]])
    assert distance_to_polyline(np.array([1.0, 0.0]), poly) == 0.0  # on the first segment
    assert distance_to_polyline(np.array([1.0, 0.5]), poly) == 0.5  # above it
    assert distance_to_polyline(np.array([3.0, 1.0]), poly) == 1.0  # beside the second
    assert np.isclose(distance_to_polyline(np.array([-3.0, -4.0]), poly), 5.0)  # past an end
