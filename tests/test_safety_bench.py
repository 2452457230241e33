"""The per-cycle benchmark runs (its figures are printed by ``python -m safety.bench``; no
wall-clock assertion here)."""

from __future__ import annotations

from safety.bench import measure_cycles, near_organ_configurations
from tests.test_safety_common import LIMITS, timed, world


def test_bench_measures_both_paths() -> None:
    scene, kin = world("cholecystectomy")
    near = near_organ_configurations(kin, scene, "liver", 5)
    assert near.shape == (5, 5)
    tips, _, _ = kin.forward5(near)
    clearance = scene.clearance_mm(tips)["liver"]
    assert ((clearance >= 2.5 - 1e-6) & (clearance <= 6.0 + 1e-6)).all()
    for qs, hold in ((timed("cholecystectomy").q_rad[:50], False), (near, True)):
        r = measure_cycles(qs, kin, scene, LIMITS, hold=hold)
        assert r["n"] == len(qs)
        assert 0.0 < r["p50_us"] <= r["p99_us"] <= r["max_us"]
