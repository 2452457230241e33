"""Table 1 of the paper, reproduced: joint-space vs position-space planner on both scenes.

Run: ``.venv/bin/python -m benchmarks.paper_table [--pairs N] [--seeds S]``.
For each scene and roadmap seed, the same random start/goal pairs (free with the planning
margin, reachable within all joint limits, >= 60 mm apart) go to both planners. Rows give
mean +- sd over the pairs both planners solved; the win rate counts pairs where the
joint-space path has the lower psi_ave.
"""

from __future__ import annotations

import argparse

import numpy as np

from planning.evaluation import run_trial, sample_pairs
from planning.kinematics import SaroaKinematics
from planning.planner import PlannerParams, make_planner
from planning.robot import load_robot
from planning.scene import BUILTIN_SCENES, load_builtin_scene

PAPER = {"joint": (31.8, 40.3, 0.214), "position": (39.5, 47.7, 0.256)}
COLUMNS = (
    ("psi_ave_deg", "psi_ave deg"),
    ("psi_max_deg", "psi_max deg"),
    ("psi_rate_max_deg_per_mm", "max dpsi/ds deg/mm"),
    ("psi_rate_rms_deg_per_mm", "psi'_RMS deg/mm"),
    ("joint_range_sum_deg", "sum joint range deg"),
    ("tip_path_length_mm", "tip path mm"),
)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=30)
    ap.add_argument("--seeds", type=int, default=3)
    args = ap.parse_args()
    robot = load_robot()
    print("paper (bladder, one pair): proposed 31.8 / 40.3 / 0.214, position 39.5 / 47.7 / 0.256")
    for name in BUILTIN_SCENES:
        scene = load_builtin_scene(name)
        kin = SaroaKinematics(robot, scene.setup)
        rows: dict[str, list[list[float]]] = {"joint": [], "position": []}
        wins = both = 0
        failed = {"joint": 0, "position": 0}
        for seed in range(args.seeds):
            params = PlannerParams(seed=seed)
            planners = [make_planner(k, kin, scene, params) for k in ("joint", "position")]
            for p in planners:
                p.build()
            pairs = sample_pairs(kin, scene, args.pairs, np.random.default_rng(100 + seed), 3.0)
            for a, b in pairs:
                trials = [run_trial(p, scene, a, b) for p in planners]
                for t in trials:
                    if t.metrics is None:
                        failed[t.planner] += 1
                if all(t.metrics is not None for t in trials):
                    both += 1
                    for t in trials:
                        m = t.metrics
                        assert m is not None
                        d = m.as_dict()
                        d["joint_range_sum_deg"] = sum(m.joint_range_deg)
                        rows[t.planner].append([float(d[c]) for c, _ in COLUMNS])  # type: ignore[arg-type]
                    jm, pm = trials[0].metrics, trials[1].metrics
                    assert jm is not None and pm is not None
                    wins += jm.psi_ave_deg < pm.psi_ave_deg
        total = args.pairs * args.seeds
        print(
            f"\n== {name}: {total} pairs ({args.seeds} seeds x {args.pairs}); solved by both "
            f"{both}; failures joint {failed['joint']}, position {failed['position']}"
        )
        header = "".join(f"{label:>24s}" for _, label in COLUMNS)
        print(f"{'planner':10s}{header}")
        for kind, vals in rows.items():
            v = np.array(vals)
            cells = "".join(
                f"{f'{v[:, i].mean():.3f} +- {v[:, i].std():.3f}':>24s}"
                for i in range(len(COLUMNS))
            )
            print(f"{kind:10s}{cells}")
        rate = 100 * wins / max(both, 1)
        print(f"win rate on psi_ave (joint < position): {wins}/{both} = {rate:.0f}%")
        jv, pv = np.array(rows["joint"]), np.array(rows["position"])
        for i, (_, label) in enumerate(COLUMNS[:5]):
            share = 100 * np.mean(jv[:, i] < pv[:, i])
            print(f"    joint lower on {label:20s}: {share:5.1f}% of pairs")


if __name__ == "__main__":
    main()
