"""The workspace: which tip positions the arm reaches, why not, and where to dock the cart.

Three questions a team asks before surgery, each a pure function of its inputs:

* :func:`classify_tips` - is this tip position reachable with the pivot constraint, and if
  not, why (above the port, outside the cavity, inside an organ, insertion, wrist out of
  the arm's reach, which joint limit);
* :func:`sector_coverage` - what fraction of the free space is reachable, per 45 deg
  azimuth sector around the port for tips tilted at most ``psi_max_deg`` (paper Eq. ang),
  and over the whole free space;
* :func:`dock` - the base placement (cart position, shoulder height, heading) with the
  best coverage of the sectors (:func:`placement_score`), keeping named points reachable.

Free tips are sampled uniformly in volume from the scene's own radial map: the free space
is star-shaped around the port (tip at depth ``d`` along ``e`` is free iff ``d < r(e)``),
so a direction drawn with weight ``r(e)^3 - m^3`` and a depth with density ``~ d^2`` on
``[m, r(e))`` (``m`` the minimum insertion) is a uniform sample of the free volume, for
analytic and mesh scenes alike.

:func:`reachable_mask` evaluates the arm's reach for the paper's kinematics under each
:class:`Reading` of its joint description (benchmarks/reachability.py compares them); for
:attr:`Reading.ELBOW_YAW` it is exactly ``SaroaKinematics.ik(...).ok`` (tested).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import differential_evolution

from planning.kinematics import ArmSetup, IKStatus, SaroaKinematics
from planning.robot import RobotDescription
from planning.scene import Scene

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int_]

SECTOR_DEG = 45.0
PSI_MAX_DEG = 45.0
COVERAGE_GOAL = 0.95
DOCK_HINT = "; another cart placement may reach it (saroa dock)"


class TipCode(enum.StrEnum):
    """Why a tip position is (not) reachable; the JSON ``code`` of ``saroa reach``."""

    REACHABLE = "reachable"
    ABOVE_PORT = "above_port"
    OUTSIDE_CAVITY = "outside_cavity"
    INSIDE_ORGAN = "inside_organ"
    TOO_SHALLOW = "too_shallow"
    TOO_DEEP = "too_deep"
    WRIST_OUT_OF_REACH = "wrist_out_of_reach"
    JOINT_LIMIT = "joint_limit"


@dataclass(frozen=True)
class TipVerdict:
    """One tip position: reachable or the reason, with the configuration when there is one.

    ``q5d_rad`` is the five-joint configuration when reachable, else None.
    """

    tip_mm_patient: tuple[float, float, float]
    code: TipCode
    reason: str
    q5d_rad: tuple[float, ...] | None

    @property
    def reachable(self) -> bool:
        """True when the arm places the tip there within all limits and the tip is free."""
        return self.code == TipCode.REACHABLE

    def as_dict(self) -> dict[str, object]:
        """The ``saroa reach --json`` row: ``tip_mm``, ``reachable``, ``reason``, plus the
        machine-readable ``code`` and ``joints_rad`` (None when unreachable)."""
        return {
            "tip_mm": list(self.tip_mm_patient),
            "reachable": self.reachable,
            "reason": self.reason,
            "code": self.code.value,
            "joints_rad": None if self.q5d_rad is None else list(self.q5d_rad),
        }


def _fmt(x: FloatArray) -> str:
    return f"({x[0]:.1f}, {x[1]:.1f}, {x[2]:.1f}) mm"


def _wrist_reason(kin: SaroaKinematics, wrist_mm: FloatArray) -> str:
    """Which reach bound the wrist point ``j5`` breaks, with value and limit."""
    w = wrist_mm - kin.shoulder_mm
    rise = float(w[2] + kin.dz_mm)  # what l2 sin q2 would have to be
    if abs(rise) > kin.l2_mm:
        return (
            f"wrist j5 {_fmt(wrist_mm)} needs the upper arm to rise {rise:.0f} mm, "
            f"beyond l2 = {kin.l2_mm:.0f} mm"
        )
    r1 = math.sqrt(kin.l2_mm**2 - rise**2)
    rho = float(math.hypot(w[0], w[1]))
    lo, hi = abs(r1 - kin.r2_mm), r1 + kin.r2_mm
    # enough decimals that the distance and the bound it breaks never print alike
    bound = lo if abs(rho - lo) < abs(rho - hi) else hi
    n = next((k for k in range(1, 7) if f"{rho:.{k}f}" != f"{bound:.{k}f}"), 6)
    return (
        f"wrist j5 {_fmt(wrist_mm)} is {rho:.{n}f} mm from the shoulder axis; "
        f"at that height the arm spans {lo:.{n}f}..{hi:.{n}f} mm"
    )


def classify_tips(kin: SaroaKinematics, scene: Scene, tips_mm: FloatArray) -> list[TipVerdict]:
    """Reachable or the first reason why not, per tip point (N, 3) mm, patient frame.

    Order: the port plane, the scene (cavity wall, organs; tip and shaft), the insertion
    depth, then the arm (wrist reach, joint limits). Non-finite rows raise ``ValueError``.
    """
    x = np.atleast_2d(np.asarray(tips_mm, dtype=np.float64))
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"tips must be (N, 3) mm, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError("tip coordinates must be finite")
    p = kin.port_mm
    v = x - p
    depth = np.linalg.norm(v, axis=1)
    below = v[:, 2] < 0.0
    unit = np.where(below[:, None], v / np.maximum(depth, 1e-12)[:, None], [0.0, 0.0, -1.0])
    free = scene.is_free(x) & below
    first = scene.boundary_primitive(unit)
    names = scene.surface_names
    res = kin.ik(x)
    out: list[TipVerdict] = []
    for i in range(x.shape[0]):
        tip = (float(x[i, 0]), float(x[i, 1]), float(x[i, 2]))
        status = IKStatus(int(res.status[i]))
        code, reason = TipCode.REACHABLE, "reachable"
        if not below[i]:
            code = TipCode.ABOVE_PORT
            reason = f"tip is {v[i, 2]:.1f} mm above the port plane; it must be below"
        elif not free[i]:
            name = names[int(first[i])]
            if int(first[i]) == 0:
                code = TipCode.OUTSIDE_CAVITY
                reason = f"tip is outside the cavity ({name} wall)"
            else:
                code = TipCode.INSIDE_ORGAN
                reason = f"tip or shaft inside the organ {name!r}"
        elif status == IKStatus.TOO_SHALLOW:
            code = TipCode.TOO_SHALLOW
            reason = (
                f"insertion {depth[i]:.1f} mm below the minimum {kin.robot.min_insertion_mm:.0f} mm"
            )
        elif status == IKStatus.TOO_DEEP:
            code = TipCode.TOO_DEEP
            reason = f"insertion {depth[i]:.1f} mm >= the forceps length {kin.forceps_mm:.0f} mm"
        elif status == IKStatus.WRIST_OUT_OF_REACH:
            code = TipCode.WRIST_OUT_OF_REACH
            wrist = x[i] - kin.forceps_mm * unit[i]
            reason = _wrist_reason(kin, wrist) + DOCK_HINT
        elif status == IKStatus.JOINT_LIMIT:
            code = TipCode.JOINT_LIMIT
            reason = "joint limit: " + kin.limit_violation(res.q5d_rad[i]) + DOCK_HINT
        q = None
        if code == TipCode.REACHABLE:
            q = tuple(float(a) for a in res.q5d_rad[i])
        out.append(TipVerdict(tip, code, reason, q))
    return out


# ----------------------------------------------------------------------------- sampling


def sample_free_tips(
    scene: Scene,
    n: int,
    rng: np.random.Generator,
    *,
    min_insertion_mm: float,
    psi_max_deg: float = 90.0,
) -> FloatArray:
    """``n`` tips (n, 3) mm uniform in the free volume with tilt ``psi <= psi_max_deg``.

    Uses the star-shaped radial map (module docstring): exact for any scene.
    """
    if n < 1:
        raise ValueError(f"n = {n} must be >= 1")
    p = scene.port_mm
    m = float(min_insertion_mm)
    cos_lo = math.cos(math.radians(min(psi_max_deg, 90.0)))
    # an upper bound of r over the cone, from a dense deterministic direction set
    k = np.arange(4096) + 0.5
    z0 = -(1.0 - (1.0 - cos_lo) * k / 4096.0)
    phi0 = np.pi * (1.0 + 5**0.5) * k
    s0 = np.sqrt(np.maximum(1.0 - z0**2, 0.0))
    grid = np.column_stack([s0 * np.cos(phi0), s0 * np.sin(phi0), z0])
    r_bound = 1.05 * float(np.max(scene.radial_distance_mm(grid)))
    weight_max = r_bound**3 - m**3
    if weight_max <= 0.0:
        raise ValueError(f"scene {scene.name}: no free space deeper than {m} mm")
    out: list[FloatArray] = []
    have = 0
    for _ in range(1000):
        batch = max(4 * (n - have), 256)
        cz = -(cos_lo + (1.0 - cos_lo) * rng.random(batch))  # cos(psi) uniform: equal area
        phi = rng.uniform(0.0, 2.0 * np.pi, batch)
        sz = np.sqrt(np.maximum(1.0 - cz**2, 0.0))
        e = np.column_stack([sz * np.cos(phi), sz * np.sin(phi), cz])
        r = scene.radial_distance_mm(e)
        w = np.maximum(r**3 - m**3, 0.0)
        keep = rng.random(batch) * weight_max < w
        e, r = e[keep], r[keep]
        d = np.cbrt(m**3 + rng.random(e.shape[0]) * (r**3 - m**3))
        out.append(p + d[:, None] * e)
        have += e.shape[0]
        if have >= n:
            break
    tips = np.concatenate(out)
    if tips.shape[0] < n:
        raise ValueError(f"scene {scene.name}: sampled {tips.shape[0]} free tips, wanted {n}")
    return tips[:n]


def azimuth_sector(tips_mm: FloatArray, port_mm: FloatArray, sector_deg: float) -> IntArray:
    """Index of the azimuth sector ``[k s, (k + 1) s)`` deg around the port, (N,)."""
    v = np.atleast_2d(tips_mm) - port_mm
    az = np.mod(np.degrees(np.arctan2(v[:, 1], v[:, 0])), 360.0)
    return np.minimum((az // sector_deg).astype(np.int_), round(360.0 / sector_deg) - 1)


# ----------------------------------------------------------------------------- coverage


@dataclass(frozen=True)
class SectorRow:
    """One azimuth sector: ``reachable`` fraction of ``n`` free tips and the main failure."""

    lo_deg: float
    hi_deg: float
    n: int
    reachable: float
    main_failure: str


@dataclass(frozen=True)
class Coverage:
    """Per-sector coverage for tilts up to ``psi_max_deg`` and the whole free space's reach."""

    scene: str
    setup: ArmSetup
    psi_max_deg: float
    sectors: tuple[SectorRow, ...]
    whole_space: float
    n_whole: int
    failures_whole: dict[str, float]

    @property
    def min_sector(self) -> float:
        """The worst sector's reachable fraction."""
        return min(s.reachable for s in self.sectors)

    def meets(self, goal: float = COVERAGE_GOAL) -> bool:
        """Every sector reaches at least ``goal``."""
        return self.min_sector >= goal

    def table(self) -> str:
        """The per-sector table, for people."""
        lines = [
            f"{self.scene}: base {tuple(round(c, 1) for c in self.setup.base_mm_patient)} mm, "
            f"yaw {self.setup.base_yaw_deg:.1f} deg; whole free space reachable "
            f"{100 * self.whole_space:.1f} % of {self.n_whole}",
            f"  sector (azimuth, deg)   tips  reachable (psi <= {self.psi_max_deg:.0f} deg)"
            "   main failure",
        ]
        for s in self.sectors:
            lines.append(
                f"  [{s.lo_deg:5.0f}, {s.hi_deg:5.0f})      {s.n:6d}  {100 * s.reachable:6.1f} %"
                f"                  {s.main_failure}"
            )
        lines.append(
            f"  worst sector {100 * self.min_sector:.1f} % "
            f"({'meets' if self.meets() else 'misses'} the {100 * COVERAGE_GOAL:.0f} % goal)"
        )
        return "\n".join(lines)

    def as_dict(self) -> dict[str, object]:
        """Plain data for JSON."""
        return {
            "scene": self.scene,
            "base_mm_patient": list(self.setup.base_mm_patient),
            "base_yaw_deg": self.setup.base_yaw_deg,
            "port_mm_patient": list(self.setup.port_mm_patient),
            "psi_max_deg": self.psi_max_deg,
            "sectors": [
                {
                    "azimuth_deg": [s.lo_deg, s.hi_deg],
                    "tips": s.n,
                    "reachable": s.reachable,
                    "main_failure": s.main_failure,
                }
                for s in self.sectors
            ],
            "min_sector": self.min_sector,
            "whole_space": self.whole_space,
            "failures_whole": self.failures_whole,
        }


def _failure_label(kin: SaroaKinematics, q5d: FloatArray, status: IntArray) -> list[str]:
    lo, hi = kin.q_min_rad, kin.q_max_rad
    labels = []
    for st, q in zip(status, q5d, strict=True):
        code = IKStatus(int(st))
        if code == IKStatus.JOINT_LIMIT:
            bad = [f"q{j + 1}" for j in range(5) if not lo[j] <= q[j] <= hi[j]]
            labels.append("joint limit " + "+".join(bad))
        else:
            labels.append(code.name.lower())
    return labels


def _shares(labels: Sequence[str], total: int) -> dict[str, float]:
    keys, counts = np.unique(np.asarray(labels, dtype=object), return_counts=True)
    order = np.argsort(-counts, kind="stable")
    return {str(keys[i]): float(counts[i]) / total for i in order}


def sector_coverage(
    kin: SaroaKinematics,
    scene: Scene,
    *,
    n_cone: int = 16000,
    n_whole: int = 20000,
    psi_max_deg: float = PSI_MAX_DEG,
    sector_deg: float = SECTOR_DEG,
    seed: int = 0,
) -> Coverage:
    """Reachable fraction per azimuth sector (tilt <= ``psi_max_deg``) and over the whole
    free space; ``n_cone`` and ``n_whole`` uniform free tips, seeded."""
    rng = np.random.default_rng(seed)
    m = kin.robot.min_insertion_mm
    cone = sample_free_tips(scene, n_cone, rng, min_insertion_mm=m, psi_max_deg=psi_max_deg)
    whole = sample_free_tips(scene, n_whole, rng, min_insertion_mm=m)
    sec = azimuth_sector(cone, scene.port_mm, sector_deg)
    res = kin.ik(cone)
    rows = []
    for k in range(round(360.0 / sector_deg)):
        sel = sec == k
        n = int(sel.sum())
        ok = res.ok[sel]
        bad = ~ok
        main = "-"
        if bad.any():
            labels = _failure_label(kin, res.q5d_rad[sel][bad], res.status[sel][bad])
            top, share = next(iter(_shares(labels, int(bad.sum())).items()))
            main = f"{top} ({100 * share:.0f} % of misses)"
        rows.append(
            SectorRow(k * sector_deg, (k + 1) * sector_deg, n, float(ok.mean()) if n else 0.0, main)
        )
    wres = kin.ik(whole)
    wbad = ~wres.ok
    fails = _failure_label(kin, wres.q5d_rad[wbad], wres.status[wbad])
    return Coverage(
        scene=scene.name,
        setup=kin.setup,
        psi_max_deg=psi_max_deg,
        sectors=tuple(rows),
        whole_space=float(wres.ok.mean()),
        n_whole=n_whole,
        failures_whole=_shares(fails, n_whole) if fails else {},
    )


# ----------------------------------------------------------------------------- readings


class Reading(enum.StrEnum):
    """Readings of the paper's joint description ("Surgical robot") that the search compares.

    * ``ELBOW_YAW`` (the product, :mod:`planning.kinematics`): q3 turns the forearm about a
      vertical axis (paper: "The elbow joint q3 is for the yaw motion"), q3 in [-90, 0] deg.
    * ``ELBOW_YAW_MIRRORED``: q3's minus sign read as the opposite turn, q3 in [0, 90] deg in
      the product's sense (the mirror image of the arm).
    * ``WRIST_BACK``: q5 sharing q2's sense of rotation, so that q5 = 0 points the forceps
      back toward the base and q5 = 104 deg is 14 deg past vertical away from it.
    * ``ELBOW_PITCH``: q3 a pitch of the forearm measured from the horizontal plane, in
      [-90, 0] deg (down), the wrist (roll about the forearm, pitch from it) unchanged and
      ``dz`` along the forearm's lower normal.
    """

    ELBOW_YAW = "elbow_yaw"
    ELBOW_YAW_MIRRORED = "elbow_yaw_mirrored"
    WRIST_BACK = "wrist_back"
    ELBOW_PITCH = "elbow_pitch"


def _inside(q5d_deg: FloatArray, lo: FloatArray, hi: FloatArray) -> BoolArray:
    return np.asarray(np.all((q5d_deg >= lo) & (q5d_deg <= hi), axis=1))


def reachable_mask(
    reading: Reading, robot: RobotDescription, setup: ArmSetup, tips_mm: FloatArray
) -> BoolArray:
    """Tips (N, 3) mm the arm reaches within all five limits under ``reading``, (N,).

    Insertion (``min_insertion_mm <= depth < forceps_length_mm``, below the port) is
    required as in :meth:`SaroaKinematics.ik`; the scene is not consulted.
    """
    x = np.atleast_2d(np.asarray(tips_mm, dtype=np.float64))
    lo, hi = np.degrees(robot.q_min_rad), np.degrees(robot.q_max_rad)
    if reading == Reading.ELBOW_PITCH:
        return _pitch_reachable(robot, setup, x, lo, hi)
    kin = SaroaKinematics(robot, setup)
    if reading == Reading.ELBOW_YAW:
        return kin.ik(x).ok
    from planning.kinematics import Branch

    branch = Branch.POSITIVE if reading == Reading.ELBOW_YAW_MIRRORED else Branch.NEGATIVE
    res = kin.ik(x, branch)
    solved = (res.status == IKStatus.OK) | (res.status == IKStatus.JOINT_LIMIT)
    q = np.degrees(np.where(solved[:, None], res.q5d_rad, 0.0))
    if reading == Reading.ELBOW_YAW_MIRRORED:
        q[:, 2] = -q[:, 2]
    else:
        q[:, 4] = 180.0 - q[:, 4]
    return np.asarray(solved & _inside(q, lo, hi))


def _pitch_geometry(robot: RobotDescription) -> tuple[float, float, float]:
    g = robot.geometry
    r2 = g.l3_mm + g.dx_mm
    return g.l2_mm, float(math.hypot(r2, g.dz_mm)), float(math.atan2(g.dz_mm, r2))


def pitch_forward(
    robot: RobotDescription, setup: ArmSetup, q5d_rad: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Forward kinematics under :attr:`Reading.ELBOW_PITCH`: ``(tip, wrist)`` (N, 3) mm.

    ``q1`` yaw, ``q2`` upper-arm elevation, ``q3`` forearm elevation (absolute, from the
    horizontal plane), ``j5 = elbow + r2 f + dz n`` with ``f`` the forearm axis and ``n``
    its lower normal in the arm plane; forceps ``d = cos q5 f + sin q5 (cos q4 n + sin q4
    z x u1)``.
    """
    q = np.atleast_2d(q5d_rad)
    g = robot.geometry
    r2 = g.l3_mm + g.dx_mm
    a1 = math.radians(setup.base_yaw_deg) + q[:, 0]
    u1 = np.column_stack([np.cos(a1), np.sin(a1), np.zeros_like(a1)])
    z = np.array([0.0, 0.0, 1.0])
    c2, s2, c3, s3 = np.cos(q[:, 1]), np.sin(q[:, 1]), np.cos(q[:, 2]), np.sin(q[:, 2])
    f = c3[:, None] * u1 + s3[:, None] * z
    n = s3[:, None] * u1 - c3[:, None] * z
    lat = np.column_stack([-np.sin(a1), np.cos(a1), np.zeros_like(a1)])
    s = np.asarray(setup.base_mm_patient, dtype=np.float64)
    elbow = s + g.l2_mm * (c2[:, None] * u1 + s2[:, None] * z)
    wrist = elbow + r2 * f + g.dz_mm * n
    c4, s4, c5, s5 = np.cos(q[:, 3]), np.sin(q[:, 3]), np.cos(q[:, 4]), np.sin(q[:, 4])
    d = c5[:, None] * f + s5[:, None] * (c4[:, None] * n + s4[:, None] * lat)
    return wrist + robot.forceps_length_mm * d, wrist


def pitch_inverse(
    robot: RobotDescription, setup: ArmSetup, tips_mm: FloatArray
) -> tuple[FloatArray, FloatArray, BoolArray]:
    """Both elbow solutions (2, N, 5) rad under :attr:`Reading.ELBOW_PITCH`, their limit
    masks (2, N) and whether the wrist point is reachable at all (N,)."""
    x = np.atleast_2d(np.asarray(tips_mm, dtype=np.float64))
    p = np.asarray(setup.port_mm_patient, dtype=np.float64)
    L = robot.forceps_length_mm
    e = x - p
    depth = np.linalg.norm(e, axis=1)
    e = e / np.maximum(depth, 1e-12)[:, None]
    w = x - L * e - np.asarray(setup.base_mm_patient, dtype=np.float64)
    l2, rf, off = _pitch_geometry(robot)
    a1 = np.arctan2(w[:, 1], w[:, 0])
    q1 = np.mod(a1 - math.radians(setup.base_yaw_deg) + np.pi, 2.0 * np.pi) - np.pi
    rho, zz = np.hypot(w[:, 0], w[:, 1]), w[:, 2]
    cg = (rho**2 + zz**2 - l2**2 - rf**2) / (2.0 * l2 * rf)
    reach = (np.abs(cg) <= 1.0) & (e[:, 2] < 0.0)
    reach &= (depth >= robot.min_insertion_mm) & (depth < L)
    cg = np.clip(cg, -1.0, 1.0)
    u1 = np.column_stack([np.cos(a1), np.sin(a1), np.zeros_like(a1)])
    lat = np.column_stack([-np.sin(a1), np.cos(a1), np.zeros_like(a1)])
    zv = np.array([0.0, 0.0, 1.0])
    lo, hi = np.degrees(robot.q_min_rad), np.degrees(robot.q_max_rad)
    sols, masks = [], []
    for sign in (1.0, -1.0):
        rel = sign * np.arccos(cg)  # the wrist-point line relative to the upper arm
        q2 = np.arctan2(zz, rho) - np.arctan2(rf * np.sin(rel), l2 + rf * np.cos(rel))
        q3 = q2 + rel + off  # the forearm axis is 'off' above the elbow-to-wrist line
        c3, s3 = np.cos(q3), np.sin(q3)
        f = c3[:, None] * u1 + s3[:, None] * zv
        n = s3[:, None] * u1 - c3[:, None] * zv
        df, dn, dl = (np.einsum("ij,ij->i", e, b) for b in (f, n, lat))
        q4 = np.arctan2(dl, dn)
        q5 = np.arctan2(np.hypot(dn, dl), df)
        q = np.column_stack([q1, q2, np.mod(q3 + np.pi, 2.0 * np.pi) - np.pi, q4, q5])
        sols.append(q)
        masks.append(reach & _inside(np.degrees(q), lo, hi))
    return np.stack(sols), np.stack(masks), reach


def _pitch_reachable(
    robot: RobotDescription, setup: ArmSetup, x: FloatArray, lo: FloatArray, hi: FloatArray
) -> BoolArray:
    del lo, hi
    _, masks, _ = pitch_inverse(robot, setup, x)
    return np.asarray(masks.any(axis=0))


# ----------------------------------------------------------------------------- docking


@dataclass(frozen=True)
class DockBounds:
    """Where the cart may stand, relative to the port: the search box of :func:`dock`.

    ``distance_mm``: horizontal port-to-shoulder distance (the cart stands beside the
    table, so not over the patient); ``height_mm``: shoulder pivot above the port (minus
    below); ``azimuth_deg``: direction from the port to the shoulder; ``yaw_deg``: the
    arm's heading at ``q1 = 0``.
    """

    distance_mm: tuple[float, float] = (400.0, 1600.0)
    height_mm: tuple[float, float] = (-200.0, 900.0)
    azimuth_deg: tuple[float, float] = (-180.0, 180.0)
    yaw_deg: tuple[float, float] = (-180.0, 180.0)


@dataclass(frozen=True)
class DockResult:
    """The best placement found, its coverage, and the named points it keeps reachable."""

    setup: ArmSetup
    coverage: Coverage
    keep_mm: tuple[tuple[float, float, float], ...]
    keep_reachable: tuple[bool, ...]
    evaluations: int

    def as_dict(self) -> dict[str, object]:
        """The ``saroa dock --json`` object: the placement, its coverage, the kept points."""
        return {
            "setup": self.setup.model_dump(mode="json"),
            "coverage": self.coverage.as_dict(),
            "meets_goal": self.coverage.meets(),
            "goal": COVERAGE_GOAL,
            "keep": [
                {"tip_mm": list(p), "reachable": ok}
                for p, ok in zip(self.keep_mm, self.keep_reachable, strict=True)
            ],
            "evaluations": self.evaluations,
        }


def placement_score(sector_reach: FloatArray, whole_reach: float) -> float:
    """What the searches maximise: the mean over sectors of ``min(reach, goal) / goal``
    (1 exactly when every sector meets :data:`COVERAGE_GOAL`; no sector counts beyond the
    goal, every sector below it counts), plus a tenth of the whole free space's reach."""
    c = np.minimum(np.asarray(sector_reach, dtype=np.float64), COVERAGE_GOAL) / COVERAGE_GOAL
    return float(c.mean()) + 0.1 * float(whole_reach)


def setup_from_placement(
    port_mm: FloatArray, distance_mm: float, azimuth_deg: float, height_mm: float, yaw_deg: float
) -> ArmSetup:
    """An :class:`ArmSetup` from polar cart coordinates around the port, rounded to 1 mm and
    0.1 deg (what a team can mark on the floor)."""
    a = math.radians(azimuth_deg)
    p = np.asarray(port_mm, dtype=np.float64)
    base = p + np.array([distance_mm * math.cos(a), distance_mm * math.sin(a), height_mm])
    yaw = (yaw_deg + 180.0) % 360.0 - 180.0
    return ArmSetup(
        port_mm_patient=(float(p[0]), float(p[1]), float(p[2])),
        base_mm_patient=(round(base[0]), round(base[1]), round(base[2])),
        base_yaw_deg=round(yaw, 1),
    )


def dock(
    robot: RobotDescription,
    scene: Scene,
    *,
    keep_mm: Sequence[Sequence[float]] = (),
    bounds: DockBounds | None = None,
    psi_max_deg: float = PSI_MAX_DEG,
    n_search: int = 1600,
    maxiter: int = 40,
    seed: int = 0,
) -> DockResult:
    """Search the base placement with the best :func:`placement_score` (every 45 deg sector
    of the tilt cone ``psi <= psi_max_deg`` counted up to the goal, then the whole free
    space's reach), with every point of ``keep_mm`` (and the scene's default start and
    goal) reachable.

    Differential evolution (scipy) over distance, azimuth, height and yaw, seeded: the
    same inputs give the same placement. ``n_search`` free tips per objective
    evaluation; the returned coverage is re-measured with :func:`sector_coverage`.
    """
    b = bounds or DockBounds()
    spec = scene.export()
    named = [tuple(float(c) for c in pt) for pt in keep_mm]
    for key in ("default_start_mm", "default_goal_mm"):
        if key in spec:
            named.append(tuple(float(c) for c in spec[key]))  # type: ignore[attr-defined]
    keep = np.asarray(named, dtype=np.float64).reshape(-1, 3)
    rng = np.random.default_rng(seed)
    m = robot.min_insertion_mm
    cone = sample_free_tips(scene, n_search, rng, min_insertion_mm=m, psi_max_deg=psi_max_deg)
    whole = sample_free_tips(scene, n_search // 2, rng, min_insertion_mm=m)
    sec = azimuth_sector(cone, scene.port_mm, SECTOR_DEG)
    n_sec = round(360.0 / SECTOR_DEG)
    per = np.maximum(np.bincount(sec, minlength=n_sec), 1)
    port = scene.port_mm
    pts = np.concatenate([cone, whole, keep])
    nc, nw = cone.shape[0], whole.shape[0]
    count = 0

    def score(v: FloatArray) -> float:
        nonlocal count
        count += 1
        kin = SaroaKinematics(robot, setup_from_placement(port, *(float(c) for c in v)))
        ok = kin.ik(pts).ok
        c = np.bincount(sec, weights=ok[:nc], minlength=n_sec) / per
        w = float(ok[nc : nc + nw].mean())
        missed = int((~ok[nc + nw :]).sum())
        return -placement_score(c, w) + missed

    box = [b.distance_mm, b.azimuth_deg, b.height_mm, b.yaw_deg]
    best = differential_evolution(
        score, box, maxiter=maxiter, popsize=10, seed=seed, tol=1e-7, polish=False, init="sobol"
    )
    setup = setup_from_placement(port, *(float(c) for c in best.x))
    kin = SaroaKinematics(robot, setup)
    cov = sector_coverage(kin, scene, psi_max_deg=psi_max_deg, seed=seed)
    ok = kin.ik(keep).ok if keep.size else np.zeros(0, dtype=bool)
    return DockResult(
        setup=setup,
        coverage=cov,
        keep_mm=tuple((float(r[0]), float(r[1]), float(r[2])) for r in keep),
        keep_reachable=tuple(bool(o) for o in ok),
        evaluations=count,
    )


# ----------------------------------------------------------------------------- design search


@dataclass(frozen=True)
class GeometryBox:
    """Ranges of the design search: upper arm ``l2``, forearm ``l3`` (``dx`` and ``dz`` kept:
    only ``l3 + dx`` and the shoulder height minus ``dz`` enter the kinematics) and forceps."""

    l2_mm: tuple[float, float] = (300.0, 1500.0)
    l3_mm: tuple[float, float] = (0.0, 1100.0)
    forceps_mm: tuple[float, float] = (300.0, 600.0)


@dataclass(frozen=True)
class DesignResult:
    """Best design found for one reading: geometry, one placement per scene, coverage."""

    reading: Reading
    robot: RobotDescription
    setups: dict[str, ArmSetup]
    sector_reach: dict[str, tuple[float, ...]]
    whole_reach: dict[str, float]
    evaluations: int

    @property
    def worst_sector(self) -> float:
        """The worst sector over all scenes."""
        return min(min(v) for v in self.sector_reach.values())


def with_geometry(
    robot: RobotDescription, l2_mm: float, l3_mm: float, forceps_mm: float
) -> RobotDescription:
    """``robot`` with other link lengths and forceps (``dx``, ``dz`` and the joints kept)."""
    g = robot.geometry.model_copy(update={"l2_mm": float(l2_mm), "l3_mm": float(l3_mm)})
    return robot.model_copy(update={"geometry": g, "forceps_length_mm": float(forceps_mm)})


def design_search(
    reading: Reading,
    robot: RobotDescription,
    scenes: Sequence[Scene],
    *,
    geometry: GeometryBox | None = None,
    placement: DockBounds | None = None,
    keep_mm: dict[str, Sequence[Sequence[float]]] | None = None,
    n_per_sector: int = 100,
    popsize: int = 8,
    maxiter: int = 80,
    seed: int = 0,
) -> DesignResult:
    """Search link lengths, forceps length and every scene's base placement together for the
    best :func:`placement_score` over all scenes' sectors under ``reading``.
    ``keep_mm[scene]`` points (and each scene's default start and goal) must stay
    reachable. Seeded differential evolution."""
    gb = geometry or GeometryBox()
    pb = placement or DockBounds()
    rng = np.random.default_rng(seed)
    n_sec = round(360.0 / SECTOR_DEG)
    data = []
    for sc in scenes:
        m = robot.min_insertion_mm
        cone = sample_free_tips(
            sc, n_per_sector * n_sec, rng, min_insertion_mm=m, psi_max_deg=PSI_MAX_DEG
        )
        whole = sample_free_tips(sc, n_per_sector * n_sec // 2, rng, min_insertion_mm=m)
        spec = sc.export()
        named = [list(map(float, p)) for p in (keep_mm or {}).get(sc.name, ())]
        named += [list(map(float, spec[k])) for k in ("default_start_mm", "default_goal_mm")]  # type: ignore[call-overload]
        keep = np.asarray(named, dtype=np.float64).reshape(-1, 3)
        sec = azimuth_sector(cone, sc.port_mm, SECTOR_DEG)
        per = np.maximum(np.bincount(sec, minlength=n_sec), 1)
        data.append(
            (sc, np.concatenate([cone, whole, keep]), cone.shape[0], whole.shape[0], sec, per)
        )
    count = 0

    def unpack(v: FloatArray) -> tuple[RobotDescription, list[ArmSetup]]:
        rb = with_geometry(robot, v[0], v[1], v[2])
        setups = [
            setup_from_placement(sc.port_mm, *(float(c) for c in v[3 + 4 * k : 7 + 4 * k]))
            for k, (sc, *_rest) in enumerate(data)
        ]
        return rb, setups

    def evaluate(v: FloatArray) -> tuple[list[FloatArray], list[float], int]:
        rb, setups = unpack(v)
        covs, wholes, missed = [], [], 0
        for (_sc, pts, nc, nw, sec, per), st in zip(data, setups, strict=True):
            ok = reachable_mask(reading, rb, st, pts)
            covs.append(np.bincount(sec, weights=ok[:nc], minlength=n_sec) / per)
            wholes.append(float(ok[nc : nc + nw].mean()))
            missed += int((~ok[nc + nw :]).sum())
        return covs, wholes, missed

    def score(v: FloatArray) -> float:
        nonlocal count
        count += 1
        covs, wholes, missed = evaluate(v)
        return -placement_score(np.concatenate(covs), float(np.mean(wholes))) + missed

    box = [gb.l2_mm, gb.l3_mm, gb.forceps_mm]
    box += [pb.distance_mm, pb.azimuth_deg, pb.height_mm, pb.yaw_deg] * len(data)
    best = differential_evolution(
        score,
        box,
        maxiter=maxiter,
        popsize=popsize,
        seed=seed,
        tol=1e-9,
        polish=False,
        init="sobol",
    )
    rb, setups = unpack(best.x)
    covs, wholes, _ = evaluate(best.x)
    names = [sc.name for sc, *_rest in data]
    return DesignResult(
        reading=reading,
        robot=rb,
        setups=dict(zip(names, setups, strict=True)),
        sector_reach={n: tuple(float(c) for c in cv) for n, cv in zip(names, covs, strict=True)},
        whole_reach=dict(zip(names, wholes, strict=True)),
        evaluations=count,
    )


MAX_POINTS = 100_000
"""``saroa reach`` answers at most this many points per call."""


def parse_tip_list(obj: object) -> FloatArray:
    """A JSON value that must be a non-empty list of ``[x, y, z]`` finite numbers (mm) ->
    (N, 3); raises ``ValueError`` naming the first bad entry."""
    if not isinstance(obj, list):
        raise ValueError(f"expected a JSON list of [x, y, z] points, got {type(obj).__name__}")
    if not obj:
        raise ValueError("the point list is empty")
    if len(obj) > MAX_POINTS:
        raise ValueError(f"{len(obj)} points: at most {MAX_POINTS} per call")
    out = np.empty((len(obj), 3))
    for i, p in enumerate(obj):
        ok = isinstance(p, list) and len(p) == 3
        ok = ok and all(isinstance(c, int | float) and not isinstance(c, bool) for c in p)
        if not ok:
            raise ValueError(f"point {i}: expected [x, y, z] numbers in mm, got {p!r:.60}")
        if not all(math.isfinite(float(c)) for c in p):
            raise ValueError(f"point {i}: coordinates must be finite, got {p!r:.60}")
        out[i] = [float(c) for c in p]
    return out
