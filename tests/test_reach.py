"""The workspace (issue 11 §1): sampling, per-tip reasons, sector coverage, readings, docking."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray
from typer.testing import CliRunner

from planning import reach as rc
from planning.kinematics import ArmSetup, IKStatus, SaroaKinematics
from planning.robot import RobotDescription, load_robot
from planning.scene import AnalyticScene, SceneSpec, load_builtin_scene
from service.cli import app

runner = CliRunner()

# Named points the rest of the product uses (service HOME, the e2e NEAR points, the HIL
# move, the scenes' default moves): they must stay reachable and valid with the geometry.
BLADDER_NAMED = [
    (810.0, 0.0, -360.0),
    (700.0, 87.0, -400.0),
    (795.0, 20.0, -365.0),
    (800.0, 30.0, -370.0),
    (790.0, 10.0, -380.0),
]


def _half_ball(radius_mm: float) -> AnalyticScene:
    """A cavity that is exactly the half ball of ``radius_mm`` below the port, no organs."""
    return AnalyticScene(
        SceneSpec(
            name="half-ball",
            description="test",
            setup=ArmSetup(port_mm_patient=(0.0, 0.0, 0.0), base_mm_patient=(0.0, -900.0, 200.0)),
            primitives=(
                {  # type: ignore[arg-type]
                    "name": "cavity",
                    "kind": "cavity",
                    "center_mm": (0.0, 0.0, 0.0),
                    "radii_mm": (radius_mm,) * 3,
                    "forbidden": "outside",
                },
            ),
            default_start_mm=(0.0, 0.0, -50.0),
            default_goal_mm=(10.0, 0.0, -50.0),
        )
    )


def test_free_tips_are_uniform_in_volume() -> None:
    # half ball of R with a minimum insertion m: depth density ~ d^2 on [m, R], so
    # E[d] = 3/4 (R^4 - m^4) / (R^3 - m^3); directions equal-area, so cos(psi) ~ U(0, 1)
    R, m, n = 200.0, 20.0, 40000
    tips = rc.sample_free_tips(_half_ball(R), n, np.random.default_rng(1), min_insertion_mm=m)
    d = np.linalg.norm(tips, axis=1)
    assert d.min() >= m and d.max() < R and np.all(tips[:, 2] < 0)
    expect = 0.75 * (R**4 - m**4) / (R**3 - m**3)
    assert abs(d.mean() - expect) < 4 * d.std() / math.sqrt(n)
    cos_psi = -tips[:, 2] / d
    assert abs(cos_psi.mean() - 0.5) < 4 * math.sqrt(1 / 12 / n)
    cone = rc.sample_free_tips(
        _half_ball(R), 5000, np.random.default_rng(2), min_insertion_mm=m, psi_max_deg=30.0
    )
    psi = np.degrees(np.arccos(-cone[:, 2] / np.linalg.norm(cone, axis=1)))
    assert psi.max() <= 30.0 and psi.min() < 3.0


def test_free_tips_cover_the_whole_cholecystectomy_cavity() -> None:
    # the cavity reaches 300 mm from the port in -x: the old +-260 mm box missed that end
    sc = load_builtin_scene("cholecystectomy")
    tips = rc.sample_free_tips(sc, 20000, np.random.default_rng(3), min_insertion_mm=10.0)
    assert np.all(sc.is_free(tips))
    assert (tips[:, 0] - sc.port_mm[0]).min() < -270.0


def _kin(robot: RobotDescription, name: str) -> tuple[SaroaKinematics, AnalyticScene]:
    sc = load_builtin_scene(name)
    return SaroaKinematics(robot, sc.setup), sc


def test_each_tip_gets_its_reason(robot: RobotDescription) -> None:
    kin, sc = _kin(robot, "bladder")
    p = sc.port_mm
    tips = np.array(
        [
            p + np.array([0.0, 0.0, 20.0]),  # above the port
            p + np.array([0.0, 0.0, -150.0]),  # the bladder's centre
            p + np.array([0.0, 0.0, -5.0]),  # 5 mm: below the minimum insertion
            p + np.array([300.0, 0.0, -20.0]),  # beyond the cavity wall
            BLADDER_NAMED[0],
        ]
    )
    v = rc.classify_tips(kin, sc, tips)
    codes = [x.code for x in v]
    assert codes[:4] == [
        rc.TipCode.ABOVE_PORT,
        rc.TipCode.INSIDE_ORGAN,
        rc.TipCode.TOO_SHALLOW,
        rc.TipCode.OUTSIDE_CAVITY,
    ]
    assert "'bladder'" in v[1].reason and "20.0 mm above" in v[0].reason
    assert codes[4] == rc.TipCode.REACHABLE and v[4].reachable and v[4].q5d_rad is not None
    tip_back = kin.forward5(np.array([v[4].q5d_rad]))[0][0]
    assert np.allclose(tip_back, tips[4], atol=1e-8)
    assert all(x.q5d_rad is None for x in v[:4])
    # a forceps shorter than the depth: insertion deeper than the forceps
    short = robot.model_copy(update={"forceps_length_mm": 100.0})
    deep = rc.classify_tips(
        SaroaKinematics(short, sc.setup), sc, np.array([p + np.array([0, 120.0, -60.0])])
    )
    assert deep[0].code == rc.TipCode.TOO_DEEP and "forceps length 100 mm" in deep[0].reason


def test_reasons_name_the_wrist_bound_and_the_joint(robot: RobotDescription) -> None:
    kin, sc = _kin(robot, "bladder")
    tips = rc.sample_free_tips(sc, 4000, np.random.default_rng(4), min_insertion_mm=10.0)
    st_ = kin.ik(tips).status
    v = rc.classify_tips(kin, sc, tips)
    for code, want in (
        (IKStatus.WRIST_OUT_OF_REACH, rc.TipCode.WRIST_OUT_OF_REACH),
        (IKStatus.JOINT_LIMIT, rc.TipCode.JOINT_LIMIT),
    ):
        idx = np.flatnonzero(st_ == code)
        if idx.size == 0:
            continue
        got = [v[i] for i in idx[:20]]
        assert all(g.code == want for g in got)
        if want == rc.TipCode.JOINT_LIMIT:
            assert all(
                " deg outside [" in g.reason and g.reason.startswith("joint limit: q") for g in got
            )
        else:
            # the stated span really excludes the stated distance
            for g in got:
                if "from the shoulder axis" in g.reason:
                    dist = float(g.reason.split(" is ")[1].split(" mm")[0])
                    lo, hi = g.reason.split("spans ")[1].split(" mm")[0].split("..")
                    assert not float(lo) <= dist <= float(hi)
    # reachable verdicts agree with the inverse kinematics, one for one
    ok = np.array([x.reachable for x in v])
    assert np.array_equal(ok, kin.ik(tips).ok)


def test_classify_rejects_non_finite(robot: RobotDescription) -> None:
    kin, sc = _kin(robot, "bladder")
    with pytest.raises(ValueError, match="finite"):
        rc.classify_tips(kin, sc, np.array([[1.0, np.nan, 0.0]]))


def test_sector_coverage_counts_what_the_ik_reaches(robot: RobotDescription) -> None:
    kin, sc = _kin(robot, "cholecystectomy")
    cov = rc.sector_coverage(kin, sc, n_cone=4000, n_whole=4000, seed=5)
    rng = np.random.default_rng(5)
    cone = rc.sample_free_tips(sc, 4000, rng, min_insertion_mm=10.0, psi_max_deg=45.0)
    whole = rc.sample_free_tips(sc, 4000, rng, min_insertion_mm=10.0)
    sec = rc.azimuth_sector(cone, sc.port_mm, 45.0)
    ok = kin.ik(cone).ok
    assert len(cov.sectors) == 8
    for k, row in enumerate(cov.sectors):
        assert row.n == int((sec == k).sum())
        assert row.reachable == pytest.approx(ok[sec == k].mean())
    assert cov.whole_space == pytest.approx(kin.ik(whole).ok.mean())
    assert sum(cov.failures_whole.values()) == pytest.approx(1.0 - cov.whole_space)
    assert cov.min_sector == min(r.reachable for r in cov.sectors)


def test_azimuth_sectors_are_half_open() -> None:
    port = np.zeros(3)
    pts = np.array([[1.0, 0.0, -1.0], [1.0, 1.0, -1.0], [0.0, -1.0, -1.0], [1.0, -1e-9, -1.0]])
    assert list(rc.azimuth_sector(pts, port, 45.0)) == [0, 1, 6, 7]


# ----------------------------------------------------------------------------- readings


def test_elbow_yaw_reading_is_the_products_kinematics(robot: RobotDescription) -> None:
    for name in ("bladder", "cholecystectomy"):
        kin, sc = _kin(robot, name)
        tips = rc.sample_free_tips(sc, 3000, np.random.default_rng(6), min_insertion_mm=1.0)
        got = rc.reachable_mask(rc.Reading.ELBOW_YAW, robot, sc.setup, tips)
        assert np.array_equal(got, kin.ik(tips).ok)


def _mirror(setup: ArmSetup) -> ArmSetup:
    p, b = setup.port_mm_patient, setup.base_mm_patient
    return ArmSetup(
        port_mm_patient=(p[0], -p[1], p[2]),
        base_mm_patient=(b[0], -b[1], b[2]),
        base_yaw_deg=-setup.base_yaw_deg,
    )


def test_mirrored_elbow_reading_is_the_mirror_image(robot: RobotDescription) -> None:
    # reading q3's minus sign as the opposite turn only mirrors the arm: the mirrored arm
    # at the mirrored base reaches exactly the mirrored tips (so it cannot add coverage)
    sc = load_builtin_scene("bladder")
    tips = rc.sample_free_tips(sc, 3000, np.random.default_rng(7), min_insertion_mm=10.0)
    mirrored = tips * np.array([1.0, -1.0, 1.0])
    a = rc.reachable_mask(rc.Reading.ELBOW_YAW, robot, sc.setup, tips)
    b = rc.reachable_mask(rc.Reading.ELBOW_YAW_MIRRORED, robot, _mirror(sc.setup), mirrored)
    assert a.any() and np.array_equal(a, b)


def test_wrist_back_reading_places_the_tip(robot: RobotDescription) -> None:
    # under WRIST_BACK, q5' = 180 deg - q5: the forceps direction written with q5' and the
    # backward zero, (-cos q5', sin q5' sin q4, -sin q5' cos q4), reproduces the tip
    sc = load_builtin_scene("cholecystectomy")
    kin = SaroaKinematics(robot, sc.setup)
    tips = rc.sample_free_tips(sc, 3000, np.random.default_rng(8), min_insertion_mm=10.0)
    ok = rc.reachable_mask(rc.Reading.WRIST_BACK, robot, sc.setup, tips)
    assert ok.any()
    res = kin.ik(tips[ok])
    q = res.q5d_rad.copy()
    q5p = np.pi - q[:, 4]
    assert np.all(np.degrees(q5p) <= 104.0 + 1e-9) and np.all(np.degrees(q5p) >= -14.0 - 1e-9)
    a = kin.base_yaw_rad + q[:, 0] + q[:, 2]
    dfx, dfy, dfz = -np.cos(q5p), np.sin(q5p) * np.sin(q[:, 3]), -np.sin(q5p) * np.cos(q[:, 3])
    d = np.column_stack([np.cos(a) * dfx - np.sin(a) * dfy, np.sin(a) * dfx + np.cos(a) * dfy, dfz])
    assert np.allclose(kin.wrist_mm(q[:, :3]) + kin.forceps_mm * d, tips[ok], atol=1e-8)


def test_elbow_pitch_reading_round_trips_through_the_port(robot: RobotDescription) -> None:
    sc = load_builtin_scene("bladder")
    # a shoulder 1.05 m behind the port where both the wrist reach and the limits hold for
    # many tips with the shipped geometry (l3 1000 mm: at (150, 0, 100) none are within limits)
    setup = ArmSetup(port_mm_patient=(750, 0, -300), base_mm_patient=(-300, 0, 100))
    tips = rc.sample_free_tips(sc, 2000, np.random.default_rng(9), min_insertion_mm=10.0)
    sols, masks, reach = rc.pitch_inverse(robot, setup, tips)
    assert reach.any() and masks.any()
    p = np.asarray(setup.port_mm_patient)
    for k in range(2):
        tip, wrist = rc.pitch_forward(robot, setup, sols[k][reach])
        assert np.allclose(tip, tips[reach], atol=1e-7)
        axis = (tip - wrist) / robot.forceps_length_mm
        off = np.cross(p - wrist, axis)
        assert np.max(np.linalg.norm(off, axis=1)) < 1e-6  # the forceps axis meets the port
    sel = masks.any(axis=0)
    assert np.array_equal(rc.reachable_mask(rc.Reading.ELBOW_PITCH, robot, setup, tips), sel)


def _lemma_tips(
    robot: RobotDescription, setup: ArmSetup, depth_mm: float, psi_deg: float
) -> NDArray[np.float64]:
    """The lemma's two tips: leaning toward the shoulder, and 90 deg clockwise of that."""
    port = np.asarray(setup.port_mm_patient)
    off = (np.asarray(setup.base_mm_patient) - port)[:2]
    toward = math.atan2(off[1], off[0])
    psi = math.radians(psi_deg)
    tips = []
    for lean in (toward, toward - math.pi / 2):
        e = [math.sin(psi) * math.cos(lean), math.sin(psi) * math.sin(lean), -math.cos(psi)]
        tips.append(port + depth_mm * np.asarray(e))
    return np.asarray(tips)


def _lemma_distance_mm(forceps_mm: float, depth_mm: float, psi_deg: float) -> float:
    """D below which the lemma claims nothing: h / tan(180 deg - theta_max)."""
    h = (forceps_mm - depth_mm) * math.sin(math.radians(psi_deg))
    t_max = math.degrees(math.acos(math.cos(math.radians(104.0)) / math.sin(math.radians(psi_deg))))
    return h / math.tan(math.radians(180.0 - t_max))


@settings(max_examples=200, deadline=None)
@given(
    l2=st.floats(300.0, 1500.0),
    l3=st.floats(0.0, 1100.0),
    forceps=st.floats(300.0, 700.0),
    extra=st.floats(0.0, 1800.0),
    az=st.floats(-180.0, 180.0),
    height=st.floats(-300.0, 1500.0),
    yaw=st.floats(-180.0, 180.0),
    depth_share=st.floats(0.05, 0.9),
    psi_deg=st.floats(21.0, 45.0),
)
def test_toward_the_cart_and_sideways_cannot_both_be_reached(
    l2: float,
    l3: float,
    forceps: float,
    extra: float,
    az: float,
    height: float,
    yaw: float,
    depth_share: float,
    psi_deg: float,
) -> None:
    """The README's lemma ("Why the elbow-yaw arm cannot tilt every way"): two tips at the
    same depth d and tilt psi > 20 deg, one leaning toward the shoulder and one leaning
    90 deg clockwise of it, are never both reachable unless atan(h / D) >= 180 deg -
    theta_max, where D is the port's horizontal distance from the shoulder axis,
    h = (L - d) sin psi the wrist's horizontal offset from the port and
    cos theta_max = cos(104 deg) / sin psi (q5 <= 104 deg); any link lengths, any placement."""
    robot = rc.with_geometry(load_robot(), l2, l3, forceps)
    d = depth_share * forceps
    dist = _lemma_distance_mm(forceps, d, psi_deg) + 1.0 + extra
    setup = rc.setup_from_placement(np.array([750.0, 0.0, -300.0]), dist, az, height, yaw)
    ok = rc.reachable_mask(
        rc.Reading.ELBOW_YAW, robot, setup, _lemma_tips(robot, setup, d, psi_deg)
    )
    assert not (ok[0] and ok[1])


@pytest.mark.parametrize(
    ("l2", "l3", "dist", "height", "yaw", "which"),
    [(948.0, 79.0, 782.0, 363.0, 171.0, 0), (600.0, 550.0, 1054.0, 138.0, -39.0, 1)],
)
def test_the_lemma_tips_are_each_reachable_alone(
    l2: float, l3: float, dist: float, height: float, yaw: float, which: int
) -> None:
    # not vacuous: each of the two tips is reachable by some design (found by search)
    robot = rc.with_geometry(load_robot(), l2, l3, 500.0)
    setup = rc.setup_from_placement(np.array([750.0, 0.0, -300.0]), dist, -90.0, height, yaw)
    ok = rc.reachable_mask(
        rc.Reading.ELBOW_YAW, robot, setup, _lemma_tips(robot, setup, 120.0, 35.0)
    )
    assert list(ok) == [which == 0, which == 1]


# ----------------------------------------------------------------------------- the shipped set-up


@pytest.mark.parametrize("name", ["bladder", "cholecystectomy"])
def test_named_points_stay_reachable_and_valid(robot: RobotDescription, name: str) -> None:
    from planning.planner import PlannerParams
    from planning.validity import tip_codes

    kin, sc = _kin(robot, name)
    pts = [tuple(sc.spec.default_start_mm), tuple(sc.spec.default_goal_mm)]
    if name == "bladder":
        pts += BLADDER_NAMED
    codes = tip_codes(kin, sc.inflated(PlannerParams().margin_mm), np.array(pts))
    assert list(codes) == [0] * len(pts), dict(zip(pts, codes, strict=True))


# ----------------------------------------------------------------------------- commands


def _run(*args: str, stdin: str | None = None) -> tuple[int, str, str]:
    res = runner.invoke(app, list(args), input=stdin)
    return res.exit_code, res.stdout, res.stderr


def test_reach_command_json_contract(tmp_path) -> None:
    f = tmp_path / "pts.json"
    f.write_text(json.dumps([list(BLADDER_NAMED[0]), [750, 0, -450], [750, 0, -250]]))
    code, out, _ = _run("reach", "--scene", "bladder", "--points", str(f), "--json")
    assert code == 0
    d = json.loads(out)
    rows = d["points"]
    assert [r["tip_mm"] for r in rows] == [list(BLADDER_NAMED[0]), [750, 0, -450], [750, 0, -250]]
    assert [r["reachable"] for r in rows] == [True, False, False]
    assert all(isinstance(r["reason"], str) and r["reason"] for r in rows)
    assert rows[1]["code"] == "inside_organ" and rows[2]["code"] == "above_port"
    assert len(rows[0]["joints_rad"]) == 5 and rows[1]["joints_rad"] is None


def test_reach_command_reads_stdin_and_prints_lines() -> None:
    code, out, _ = _run("reach", "--points", "-", stdin="[[810, 0, -360], [750, 0, -305]]")
    assert code == 0
    lines = out.strip().splitlines()
    assert lines[0] == "(810.0, 0.0, -360.0) mm: reachable"
    assert "below the minimum" in lines[1] and lines[-1] == "1 of 2 reachable in bladder"


@pytest.mark.parametrize(
    ("stdin", "msg"),
    [
        ("not json", "--points: Expecting value"),
        ("{}", "expected a JSON list"),
        ("[]", "empty"),
        ("[[1, 2]]", "point 0: expected [x, y, z]"),
        ('[[1, 2, "3"]]', "point 0: expected [x, y, z]"),
        ("[[1, 2, true]]", "point 0: expected [x, y, z]"),
        ("[[1, 2, 1e999]]", "point 0: coordinates must be finite"),
        ("[[1, 2, NaN]]", "point 0: coordinates must be finite"),
        ("[" * 100000 + "]" * 100000, "--points:"),
    ],
)
def test_reach_command_bad_input_exits_2_with_one_line(stdin: str, msg: str) -> None:
    code, out, err = _run("reach", "--points", "-", stdin=stdin)
    assert code == 2 and out == ""
    assert err.startswith("error: ") and msg in err and len(err.strip().splitlines()) == 1


def test_reach_command_bad_scene_and_file_exit_2(tmp_path) -> None:
    code, _, err = _run("reach", "--scene", "kidney", "--points", "-", stdin="[[1, 2, 3]]")
    assert code == 2 and "unknown scene" in err
    code, _, err = _run("reach", "--points", str(tmp_path / "missing.json"))
    assert code == 2 and "No such file" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("name", ["bladder", "cholecystectomy"])
def test_saroa_dock_does_no_worse_than_the_shipped_set_up(name: str) -> None:
    # the shipped set-up (planning/data/scenes.toml) predates the advisor: what `saroa dock`
    # proposes must score at least as well (its own objective, the same sampling)
    code, out, _ = _run("dock", "--scene", name, "--json")
    assert code == 0
    d = json.loads(out)
    sc = load_builtin_scene(name)
    shipped = rc.sector_coverage(SaroaKinematics(load_robot(), sc.setup), sc)
    s_shipped = rc.placement_score(
        np.array([r.reachable for r in shipped.sectors]), shipped.whole_space
    )
    s_dock = rc.placement_score(
        np.array([r["reachable"] for r in d["coverage"]["sectors"]]),
        d["coverage"]["whole_space"],
    )
    assert s_dock >= s_shipped - 0.01, (s_dock, s_shipped, d["setup"])
    cov = d["coverage"]
    assert len(cov["sectors"]) == 8 and cov["min_sector"] == min(
        s["reachable"] for s in cov["sectors"]
    )
    assert d["meets_goal"] == (cov["min_sector"] >= 0.95)
    assert all(k["reachable"] for k in d["keep"])  # the scene's default start and goal


def test_saroa_dock_bad_keep_exits_2() -> None:
    code, out, err = _run("dock", "--scene", "bladder", "--keep", "1,2")
    assert code == 2 and out == "" and "--keep: expected X,Y,Z" in err
