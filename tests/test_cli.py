"""The command line: JSON contract, exit codes and one-line reasons for bad input."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from planning.metrics import psi_rad
from service.cli import app

runner = CliRunner()


def _run(*args: str) -> tuple[int, str, str]:
    res = runner.invoke(app, list(args))
    return res.exit_code, res.stdout, res.stderr


def test_plan_json_contract() -> None:
    code, out, _ = _run("plan", "--scene", "bladder", "--json")
    assert code == 0
    d = json.loads(out)
    for key in (
        "status",
        "reason",
        "planner",
        "planning_time_s",
        "path",
        "metrics",
        "port_mm",
        "forceps_length_mm",
    ):
        assert key in d
    assert d["status"] == "success" and d["planner"] == "joint"
    wp = d["path"][0]
    assert len(wp["joints_rad"]) == 5 and len(wp["tip_mm"]) == 3 and len(wp["wrist_mm"]) == 3
    m = d["metrics"]
    for key in (
        "psi_ave_deg",
        "psi_max_deg",
        "psi_rate_max_deg_per_mm",
        "psi_rate_rms_deg_per_mm",
        "joint_range_deg",
        "min_clearance_mm",
    ):
        assert key in m
    # an independent check of the reported psi_max from the reported tips
    tips = np.array([p["tip_mm"] for p in d["path"]])
    psi = np.degrees(psi_rad(tips, np.array(d["port_mm"])))
    assert math.isclose(m["psi_max_deg"], psi.max(), abs_tol=0.05)
    # the forceps axis passes through the port: port lies on the wrist-tip segment
    w, x, p = np.array(wp["wrist_mm"]), np.array(wp["tip_mm"]), np.array(d["port_mm"])
    assert math.isclose(np.linalg.norm(x - w), d["forceps_length_mm"], rel_tol=1e-9)
    assert np.linalg.norm(np.cross(x - w, p - w)) / np.linalg.norm(x - w) < 1e-6


def test_plan_position_planner_and_explicit_points() -> None:
    code, out, _ = _run(
        "plan",
        "--scene",
        "cholecystectomy",
        "--planner",
        "position",
        "--start",
        "700,20,-330",
        "--goal",
        "560,-40,-400",
        "--json",
    )
    assert code == 0
    d = json.loads(out)
    assert d["planner"] == "position" and d["status"] == "success"
    assert np.allclose(d["path"][0]["tip_mm"], [700, 20, -330], atol=1e-6)
    assert np.allclose(d["path"][-1]["tip_mm"], [560, -40, -400], atol=1e-6)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--start", "1,2"), "--start: expected X,Y,Z in mm"),
        (("--start", "a,b,c"), "--start: expected three numbers"),
        (("--goal", "nan,0,-400"), "--goal: coordinates must be finite"),
        (("--scene", "kidney"), "unknown scene 'kidney'"),
        (("--start", "750,0,-450"), "inside an organ"),
        (("--start", "750,0,-200"), "above the port"),
        (("--start", "705,-26,-330"), "out of the arm's reach"),
        (("--planner", "rrt"), "--planner must be joint or position"),
    ],
)
def test_bad_input_exits_2_with_one_line(args: tuple[str, ...], message: str) -> None:
    code, out, err = _run("plan", *args, "--json")
    assert code == 2
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], err


def test_scene_export_lists_primitives() -> None:
    code, out, _ = _run("scene", "export", "bladder", "--json")
    assert code == 0
    d = json.loads(out)
    assert d["port_mm"] == [750.0, 0.0, -300.0]
    names = [p["name"] for p in d["primitives"]]
    assert names == ["cavity", "bladder"]
    assert d["primitives"][1]["radii_mm"] == [75.0, 75.0, 75.0]
    code, _, err = _run("scene", "export", "nowhere")
    assert code == 2 and "unknown scene" in err


def test_plot_writes_pngs(tmp_path) -> None:
    code, _, _ = _run("plot", "--scene", "bladder", "--out", str(tmp_path))
    assert code == 0
    files = sorted(p.name for p in tmp_path.iterdir())
    assert files == ["bladder_profile.png", "bladder_spaces.png"]
    for f in tmp_path.iterdir():
        assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f.stat().st_size > 10_000
