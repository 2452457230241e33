"""The workspace: per-sector coverage of each scene, the docking search, the design search.

Run (under ``nice -n 10`` on the shared machine):

* ``.venv/bin/python -m benchmarks.reachability``: for the shipped geometry and set-ups, the
  per-sector table (45 deg azimuth sectors around the port, tilt psi <= 45 deg) and the
  reach of the whole free space, per scene, with the main reason per sector (seconds);
* ``... --dock``: re-runs ``saroa dock``'s search per scene and compares it with the
  shipped set-up data (about a minute on an idle machine);
* ``... --search``: the design search behind the shipped geometry: link lengths, forceps
  length and both scenes' placements together, for each :class:`planning.reach.Reading`
  of the paper's joint description, in a box that includes placements no cart allows,
  then for the product's reading in the cart's box (several minutes per reading).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence

from planning.kinematics import SaroaKinematics
from planning.reach import (
    COVERAGE_GOAL,
    DockBounds,
    Reading,
    design_search,
    dock,
    sector_coverage,
)
from planning.robot import RobotDescription, load_robot
from planning.scene import BUILTIN_SCENES, load_builtin_scene

# named points the product uses besides the scenes' defaults (service HOME is the bladder's
# default start; the e2e NEAR points; the HIL move goes HOME -> NEAR[0])
KEEP: dict[str, Sequence[Sequence[float]]] = {
    "bladder": [(795.0, 20.0, -365.0), (800.0, 30.0, -370.0), (790.0, 10.0, -380.0)]
}
ANY_PLACEMENT = DockBounds(distance_mm=(0.0, 2000.0), height_mm=(-300.0, 1500.0))


def _geometry_line(robot: RobotDescription) -> str:
    g = robot.geometry
    return (
        f"l2 {g.l2_mm:.0f} mm, l3 {g.l3_mm:.0f} mm, dx {g.dx_mm:.0f} mm, dz {g.dz_mm:.0f} mm, "
        f"forceps {robot.forceps_length_mm:.0f} mm"
    )


def shipped() -> None:
    """The per-sector tables of the shipped geometry and set-up data."""
    robot = load_robot()
    print(f"geometry: {_geometry_line(robot)}")
    for name in BUILTIN_SCENES:
        scene = load_builtin_scene(name)
        cov = sector_coverage(SaroaKinematics(robot, scene.setup), scene)
        print(cov.table())
        top = ", ".join(f"{k} {100 * v:.1f} %" for k, v in list(cov.failures_whole.items())[:4])
        print(f"  whole free space, unreachable because: {top}")


def docking() -> None:
    """``saroa dock`` per scene beside the shipped set-up."""
    robot = load_robot()
    for name in BUILTIN_SCENES:
        scene = load_builtin_scene(name)
        t0 = time.perf_counter()
        res = dock(robot, scene, keep_mm=KEEP.get(name, ()))
        dt = time.perf_counter() - t0
        same = res.setup == scene.setup
        print(
            f"{name}: dock {res.setup.base_mm_patient} mm yaw {res.setup.base_yaw_deg} deg "
            f"({res.evaluations} evaluations, {dt:.0f} s); shipped {scene.setup.base_mm_patient}"
            f" yaw {scene.setup.base_yaw_deg}: {'same' if same else 'DIFFERENT'}; worst sector "
            f"{100 * res.coverage.min_sector:.1f} %, keeps {all(res.keep_reachable)}"
        )


def search(popsize: int, maxiter: int, per_sector: int) -> None:
    """The design search per reading (any placement), then the product's in the cart box."""
    robot = load_robot()
    scenes = [load_builtin_scene(n) for n in BUILTIN_SCENES]
    runs: list[tuple[Reading, DockBounds, dict[str, Sequence[Sequence[float]]] | None]]
    runs = [(r, ANY_PLACEMENT, None) for r in Reading if r != Reading.ELBOW_YAW_MIRRORED]
    runs.append((Reading.ELBOW_YAW, DockBounds(), KEEP))
    print(
        "(ELBOW_YAW_MIRRORED is the mirror image of ELBOW_YAW, tests/test_reach.py; not run)\n"
        f"goal: every 45 deg sector >= {100 * COVERAGE_GOAL:.0f} % for psi <= 45 deg"
    )
    for reading, box, keep in runs:
        t0 = time.perf_counter()
        res = design_search(
            reading,
            robot,
            scenes,
            placement=box,
            keep_mm=keep,
            n_per_sector=per_sector,
            popsize=popsize,
            maxiter=maxiter,
            seed=1,
        )
        where = "any placement" if box is ANY_PLACEMENT else "cart box, named points kept"
        print(
            f"\n{reading} ({where}): worst sector {100 * res.worst_sector:.1f} % "
            f"[{_geometry_line(res.robot)}] {res.evaluations} evaluations, "
            f"{time.perf_counter() - t0:.0f} s"
        )
        for name, st in res.setups.items():
            cells = " ".join(f"{100 * c:5.1f}" for c in res.sector_reach[name])
            print(
                f"    {name:16s} base {st.base_mm_patient} yaw {st.base_yaw_deg:6.1f}: "
                f"sectors {cells} %; whole {100 * res.whole_reach[name]:.1f} %"
            )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dock", action="store_true", help="re-run the docking search")
    ap.add_argument("--search", action="store_true", help="run the design search")
    ap.add_argument("--popsize", type=int, default=8)
    ap.add_argument("--maxiter", type=int, default=80)
    ap.add_argument("--per-sector", type=int, default=100, help="search tips per sector")
    args = ap.parse_args()
    shipped()
    if args.dock:
        docking()
    if args.search:
        search(args.popsize, args.maxiter, args.per_sector)


if __name__ == "__main__":
    main()
