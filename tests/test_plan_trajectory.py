"""The timed trajectory is part of the plan (issue 11 §4): ``saroa plan --json`` carries a
``trajectory`` object, and the service's plan reply carries it on request (``saroa client
plan --json --trajectory``). Both come from one builder, ``planning.timing.trajectory_json``;
every check here reads only the JSON."""

from __future__ import annotations

import json
import socket
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from planning.robot import load_robot
from service import api
from service.cli import app

runner = CliRunner()
TRAJECTORY_KEYS = {
    "duration_s",
    "control_period_s",
    "t_s",
    "q_rad",
    "qd_rad_s",
    "qdd_rad_s2",
    "limit_ratios",
    "limits_used",
    "status",
    "reason",
}
LIMIT_KEYS = {"q_min_rad", "q_max_rad", "qd_max_rad_s", "qdd_max_rad_s2", "qddd_max_rad_s3"}


def check_trajectory(t: dict[str, object], first_q: list[float], last_q: list[float]) -> None:
    """What a tool can check from the object alone: times at the control period, rest at
    both ends, and every limit in ``limits_used`` at every sample (jerk: acceleration steps
    over T and position third differences over T^3)."""
    assert set(t) == TRAJECTORY_KEYS
    assert t["status"] == "success", t["reason"]
    period = float(t["control_period_s"])  # type: ignore[arg-type]
    ts = np.asarray(t["t_s"])
    q, qd, qdd = (np.asarray(t[k]) for k in ("q_rad", "qd_rad_s", "qdd_rad_s2"))
    assert q.shape == qd.shape == qdd.shape == (ts.size, 5) and ts.size > 100
    np.testing.assert_allclose(np.diff(ts), period, atol=1e-12)
    assert ts[-1] == pytest.approx(float(t["duration_s"]))  # type: ignore[arg-type]
    np.testing.assert_allclose(q[0], first_q, atol=1e-12)
    np.testing.assert_allclose(q[-1], last_q, atol=1e-12)
    assert not np.any(qd[[0, -1]]) and not np.any(qdd[[0, -1]])
    lim = t["limits_used"]
    assert isinstance(lim, list) and len(lim) == 5 and all(set(x) == LIMIT_KEYS for x in lim)
    robot = load_robot()
    np.testing.assert_allclose([x["qddd_max_rad_s3"] for x in lim], robot.qddd_max_rad_s3)
    col = {k: np.array([x[k] for x in lim]) for k in LIMIT_KEYS}
    assert np.all(q >= col["q_min_rad"] - 1e-9) and np.all(q <= col["q_max_rad"] + 1e-9)
    assert np.all(np.abs(qd) <= col["qd_max_rad_s"] * (1 + 1e-6))
    assert np.all(np.abs(qdd) <= col["qdd_max_rad_s2"] * (1 + 1e-6))
    assert np.all(np.abs(np.diff(qdd, axis=0)) / period <= col["qddd_max_rad_s3"] * (1 + 1e-6))
    third = np.abs(np.diff(q, 3, axis=0)) / period**3
    assert np.all(third <= col["qddd_max_rad_s3"] * (1 + 1e-3))
    r = t["limit_ratios"]
    assert isinstance(r, dict) and set(r) == {"qd", "qdd", "qddd", "tip_speed"}
    assert max(r["qddd"]) <= 1 + 1e-6


def test_plan_json_carries_the_trajectory_with_the_scene_defaults() -> None:
    res = runner.invoke(app, ["plan", "--scene", "bladder", "--json"])
    assert res.exit_code == 0, res.stdout
    d = json.loads(res.stdout)
    assert d["status"] == "success"
    path = d["path"]
    check_trajectory(d["trajectory"], path[0]["joints_rad"], path[-1]["joints_rad"])
    # the text form says how it was timed
    text = runner.invoke(app, ["plan", "--scene", "cholecystectomy"])
    assert text.exit_code == 0 and "trajectory success: timed:" in text.stdout


def test_a_failed_plan_has_no_trajectory() -> None:
    res = runner.invoke(app, ["plan", "--scene", "bladder", "--goal", "750,0,-450", "--json"])
    d = json.loads(res.stdout) if res.stdout.strip().startswith("{") else None
    if d is None:  # refused as input (exit 2, one line): nothing was planned
        assert res.exit_code == 2
        return
    assert res.exit_code == 1 and d["status"] != "success" and d["trajectory"] is None


def test_the_request_field_defaults_off_and_the_reply_field_is_optional() -> None:
    req = api.PlanRequest(goal=api.TipTarget(tip_mm=(800.0, 30.0, -370.0)))
    assert req.include_trajectory is False
    assert api.PlanRequest.model_validate_json(
        req.model_copy(update={"include_trajectory": True}).model_dump_json()
    ).include_trajectory
    schema = api.json_schemas()
    assert "include_trajectory" in schema["PlanRequest"]["properties"]
    assert "trajectory" in schema["PlanResponse"]["properties"]
    with pytest.raises(api.PayloadError):  # still strict: a misspelt flag is an error
        api.parse_payload(
            b'{"goal": {"tip_mm": [800, 30, -370]}, "trajectory": true}', api.PlanRequest
        )


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def endpoint(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    from service.server import SaroaService
    from service.settings import load_settings

    d: Path = tmp_path_factory.mktemp("svc")
    ep = f"tcp/127.0.0.1:{_free_port()}"
    svc = SaroaService(
        load_settings(listen=ep, recordings_dir=d / "rec", journal_path=d / "j.jsonl")
    )
    svc.start()
    assert svc.worker is not None
    svc.worker.wait_ready(
        timeout_s=600.0
    )  # the planning process imports toppra: slow when the machine is busy
    yield ep
    svc.stop("tests done")


def test_client_plan_json_trajectory_carries_what_will_run(endpoint: str) -> None:
    goal = ["--goal", "800,30,-370", "--connect", endpoint, "--json"]
    res = runner.invoke(app, ["client", "plan", *goal, "--trajectory"])
    assert res.exit_code == 0, res.stdout
    d = json.loads(res.stdout)
    assert d["status"] == "success" and d["plan_id"]
    t = d["trajectory"]
    check_trajectory(t, t["q_rad"][0], d["path"][-1]["joints_rad"])
    assert len(t["t_s"]) == d["n_setpoints"] and t["duration_s"] == d["duration_s"]
    # without the flag the reply stays small: no trajectory
    plain = runner.invoke(app, ["client", "plan", *goal])
    assert plain.exit_code == 0, plain.stdout
    assert json.loads(plain.stdout)["trajectory"] is None
    # the Python client's keyword asks for it too
    from service.client import SaroaClient

    with SaroaClient(endpoint, timeout_s=60.0) as c:
        resp = c.plan(
            api.PlanRequest(goal=api.TipTarget(tip_mm=(800.0, 30.0, -370.0))), trajectory=True
        )
    assert resp.trajectory is not None and resp.trajectory["status"] == "success"
