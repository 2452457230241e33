"""Shared fixtures: the packaged robot, the paper's scenes and their kinematics."""

from __future__ import annotations

import pytest

from planning.kinematics import SaroaKinematics
from planning.robot import RobotDescription, load_robot
from planning.scene import AnalyticScene, load_builtin_scene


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
