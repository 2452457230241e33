"""Shared fixtures: the packaged robot, the paper's scenes and their kinematics."""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator

import pytest

from planning.kinematics import SaroaKinematics
from planning.robot import RobotDescription, load_robot
from planning.scene import AnalyticScene, load_builtin_scene
from tests.rig import RIG_FEEDBACK_TIMEOUT_S

# the test rig's timing profile (tests/rig.py): every service built from settings, here or
# in a subprocess, runs with the rig's feedback watchdog unless a test sets its own
os.environ.setdefault("SAROA_BUS__FEEDBACK_TIMEOUT_S", str(RIG_FEEDBACK_TIMEOUT_S))


@pytest.fixture(scope="session")
def robot() -> RobotDescription:
    return load_robot()


@pytest.fixture(scope="session", params=["bladder", "cholecystectomy"])
def scene(request: pytest.FixtureRequest) -> AnalyticScene:
    return load_builtin_scene(request.param)


@pytest.fixture(scope="session")
def bladder() -> AnalyticScene:
    return load_builtin_scene("bladder")


@pytest.fixture(scope="session")
def kin(robot: RobotDescription, scene: AnalyticScene) -> SaroaKinematics:
    return SaroaKinematics(robot, scene.setup)


@pytest.fixture(scope="session")
def bladder_kin(robot: RobotDescription, bladder: AnalyticScene) -> SaroaKinematics:
    return SaroaKinematics(robot, bladder.setup)


@pytest.fixture(autouse=True)
def _no_log_handler_outlives_its_test() -> Iterator[None]:
    """A command run in-process (``saroa serve``'s ``logging.basicConfig(force=True)``)
    points the root logger at the test's captured stderr; once pytest closes that stream,
    every later log line of a service thread printed "--- Logging error ---" and its stack."""
    root = logging.getLogger()
    before = list(root.handlers)
    yield
    for handler in root.handlers[:]:
        if handler not in before:
            root.removeHandler(handler)
