"""The honest Table 1 (issue 11 §6): strata, ties counted as ties, bootstrap intervals."""

from __future__ import annotations

import math
from dataclasses import fields

import numpy as np
import pytest

from planning.evaluation import (
    PAPER_PSI_DEG,
    TIE_TOLERANCE,
    Stratum,
    bootstrap_shares,
    metric_row,
    opposite_sides,
    paired_outcomes,
    sample_pairs,
    table_columns,
)
from planning.kinematics import SaroaKinematics
from planning.metrics import PathMetrics, psi_rad
from planning.scene import AnalyticScene
from planning.validity import tip_codes


def test_paper_pairs_are_in_the_papers_regime(kin: SaroaKinematics, scene: AnalyticScene) -> None:
    pairs = sample_pairs(kin, scene, 40, np.random.default_rng(1), 3.0, stratum=Stratum.PAPER)
    assert pairs.shape == (40, 2, 3)
    psi = np.degrees(psi_rad(pairs.reshape(-1, 3), scene.port_mm))
    assert psi.min() >= PAPER_PSI_DEG[0] and psi.max() <= PAPER_PSI_DEG[1]
    for a, b in pairs:
        assert opposite_sides(a, b, scene.port_mm)
        assert np.linalg.norm(a - b) >= 60.0
    codes = tip_codes(kin, scene.inflated(3.0), pairs.reshape(-1, 3))
    assert np.all(codes == 0)


def test_uniform_pairs_keep_the_requested_count(kin: SaroaKinematics, scene: AnalyticScene) -> None:
    pairs = sample_pairs(kin, scene, 25, np.random.default_rng(2), 3.0)
    assert pairs.shape == (25, 2, 3)
    # the uniform stratum is not restricted to one side or tilt band
    psi = np.degrees(psi_rad(pairs.reshape(-1, 3), scene.port_mm))
    assert psi.max() > PAPER_PSI_DEG[1]


def test_opposite_sides_of_the_port_axis() -> None:
    p = np.array([750.0, 0.0, -300.0])
    assert opposite_sides(p + np.array([50, 0, -50]), p + np.array([-10, 30, -60]), p)
    assert not opposite_sides(p + np.array([50, 0, -50]), p + np.array([10, 60, -60]), p)


def test_ties_are_ties_not_losses() -> None:
    ours = np.array([10.0, 10.0, 10.0, 10.0])
    theirs = np.array([11.0, 10.0, 10.005, 9.0])
    assert list(paired_outcomes(ours, theirs, 0.01)) == [1, 0, 0, -1]


def test_bootstrap_shares_and_intervals() -> None:
    rng = np.random.default_rng(3)
    o = np.array([1] * 170 + [0] * 10 + [-1] * 20)
    sh = bootstrap_shares(o, rng)
    assert (sh.win, sh.tie, sh.loss) == (0.85, 0.05, 0.10)
    for v, (lo, hi) in ((sh.win, sh.win_ci), (sh.tie, sh.tie_ci), (sh.loss, sh.loss_ci)):
        assert lo <= v <= hi
    # a binomial share's 95 % interval is about +-1.96 sqrt(p (1 - p) / n) wide
    half = 1.96 * math.sqrt(0.85 * 0.15 / 200)
    assert sh.win_ci[0] == pytest.approx(0.85 - half, abs=0.015)
    assert sh.win_ci[1] == pytest.approx(0.85 + half, abs=0.015)
    assert "win  85.0 %" in sh.text()
    every = bootstrap_shares(np.ones(50, dtype=np.int_), rng)
    assert every.win_ci == (1.0, 1.0) and every.loss == 0.0
    with pytest.raises(ValueError, match="no paired"):
        bootstrap_shares(np.zeros(0, dtype=np.int_), rng)


def test_metric_row_sums_the_joint_ranges() -> None:
    kw: dict[str, object] = {
        "psi_ave_deg": 30.0,
        "psi_max_deg": 40.0,
        "psi_rate_max_deg_per_mm": 0.2,
        "psi_rate_rms_deg_per_mm": 0.1,
        "joint_range_deg": [1.0, 2.0, 3.0, 4.0, 5.0],
        "min_clearance_mm": {"bladder": 3.0},
        "tip_path_length_mm": 80.0,
    }
    if "retraction_mm" in {f.name for f in fields(PathMetrics)}:
        kw["retraction_mm"] = 1.5
    row = metric_row(PathMetrics(**kw))  # type: ignore[arg-type]
    assert row["joint_range_sum_deg"] == 15.0 and row["psi_rate_rms_deg_per_mm"] == 0.1
    assert set(row) == set(table_columns()) and set(row) <= set(TIE_TOLERANCE)
