"""Reachable fraction of each scene's free space for the chosen geometry and base placement.

Run: ``.venv/bin/python -m benchmarks.reachability``.
"""

from __future__ import annotations

import numpy as np

from planning.kinematics import IK_REASONS, IKStatus, SaroaKinematics
from planning.robot import load_robot
from planning.scene import BUILTIN_SCENES, load_builtin_scene


def main(n: int = 20000) -> None:
    """Print, per scene, the reachable fraction and why the rest is not reachable."""
    robot = load_robot()
    g = robot.geometry
    print(
        f"geometry: l2 {g.l2_mm:.0f} mm, l3 {g.l3_mm:.0f} mm, dx {g.dx_mm:.0f} mm, "
        f"dz {g.dz_mm:.0f} mm, forceps {robot.forceps_length_mm:.0f} mm"
    )
    rng = np.random.default_rng(0)
    for name in BUILTIN_SCENES:
        scene = load_builtin_scene(name)
        kin = SaroaKinematics(robot, scene.setup)
        p = scene.port_mm
        pts: list[np.ndarray] = []
        have = 0
        while have < n:
            x = p + rng.uniform([-260.0, -260.0, -300.0], [260.0, 260.0, 0.0], size=(4 * n, 3))
            depth = np.linalg.norm(x - p, axis=1)
            x = x[scene.is_free(x) & (depth >= robot.min_insertion_mm)]
            pts.append(x)
            have += x.shape[0]
        sample = np.concatenate(pts)[:n]
        res = kin.ik(sample)
        counts = np.bincount(res.status, minlength=len(IKStatus)) / n
        print(
            f"{name}: base {scene.setup.base_mm_patient} mm, yaw {scene.setup.base_yaw_deg} deg; "
            f"reachable {100 * counts[IKStatus.OK]:.1f}% of {n} free samples"
        )
        for code in IKStatus:
            if code != IKStatus.OK and counts[code] > 0:
                print(f"    {100 * counts[code]:5.1f}%  {IK_REASONS[code]}")
        if (res.status == IKStatus.JOINT_LIMIT).any():
            bad = res.q5d_rad[res.status == IKStatus.JOINT_LIMIT]
            over = (bad < kin.q_min_rad) | (bad > kin.q_max_rad)
            share = ", ".join(f"q{j + 1} {100 * over[:, j].mean():.0f}%" for j in range(5))
            print(f"    joint-limit cases by joint: {share}")


if __name__ == "__main__":
    main()
