"""The Saroa holder arm's description: joints, limits, link geometry and forceps.

The description is data (``planning/data/saroa.toml``), validated by pydantic. Limits are
written in degrees in the file, where people read them, and exposed in radians. The paper
gives the position limits only; velocity and acceleration limits and the link lengths are
our choices (see the README, "Robot model").
"""

from __future__ import annotations

import math
import tomllib
from functools import cached_property
from importlib import resources
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator

FloatArray = NDArray[np.float64]

JOINT_NAMES = ("q1", "q2", "q3", "q4", "q5")


class JointSpec(BaseModel):
    """One joint's limits, in the units people read (degrees)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    role: str
    min_deg: float
    max_deg: float
    vel_max_deg_s: float = Field(gt=0)
    acc_max_deg_s2: float = Field(gt=0)
    jerk_max_deg_s3: float = Field(gt=0)

    @model_validator(mode="after")
    def _ordered(self) -> JointSpec:
        if not (math.isfinite(self.min_deg) and math.isfinite(self.max_deg)):
            raise ValueError(f"joint {self.name}: limits must be finite")
        if self.min_deg >= self.max_deg:
            raise ValueError(
                f"joint {self.name}: min_deg {self.min_deg} must be below max_deg {self.max_deg}"
            )
        return self


class LinkGeometry(BaseModel):
    """Link lengths of the arm, mm (paper Fig. 2 names them; it gives no numbers).

    ``l2_mm``: upper arm, shoulder pitch axis (q2) to elbow yaw axis (q3).
    ``l3_mm``: forearm, elbow yaw axis to the wrist roll joint (q4), horizontal.
    ``dx_mm``: horizontal distance along the forearm from q4 to the wrist pitch joint j5 (q5).
    ``dz_mm``: vertical drop from the elbow to j5 (the wrist hangs below the forearm).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    l2_mm: float = Field(gt=0)
    l3_mm: float = Field(ge=0)
    dx_mm: float = Field(ge=0)
    dz_mm: float

    @model_validator(mode="after")
    def _forearm(self) -> LinkGeometry:
        if self.l3_mm + self.dx_mm <= 0:
            raise ValueError("l3_mm + dx_mm must be positive")
        return self


class RobotDescription(BaseModel):
    """The whole arm: five joints, link geometry and the forceps."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    forceps_length_mm: float = Field(gt=0)
    min_insertion_mm: float = Field(ge=0, description="tip depth below the port, mm")
    geometry: LinkGeometry
    joints: tuple[JointSpec, JointSpec, JointSpec, JointSpec, JointSpec]

    @model_validator(mode="after")
    def _names(self) -> RobotDescription:
        names = tuple(j.name for j in self.joints)
        if names != JOINT_NAMES:
            raise ValueError(f"joints must be named {JOINT_NAMES} in order, got {names}")
        return self

    @cached_property
    def q_min_rad(self) -> FloatArray:
        """Lower position limits, shape (5,), rad."""
        return np.radians([j.min_deg for j in self.joints])

    @cached_property
    def q_max_rad(self) -> FloatArray:
        """Upper position limits, shape (5,), rad."""
        return np.radians([j.max_deg for j in self.joints])

    @cached_property
    def qd_max_rad_s(self) -> FloatArray:
        """Velocity limits, shape (5,), rad/s."""
        return np.radians([j.vel_max_deg_s for j in self.joints])

    @cached_property
    def qdd_max_rad_s2(self) -> FloatArray:
        """Acceleration limits, shape (5,), rad/s^2."""
        return np.radians([j.acc_max_deg_s2 for j in self.joints])

    @cached_property
    def qddd_max_rad_s3(self) -> FloatArray:
        """Jerk limits, shape (5,), rad/s^3."""
        return np.radians([j.jerk_max_deg_s3 for j in self.joints])


def load_robot(path: str | Path | None = None) -> RobotDescription:
    """Load and validate a robot description TOML; the packaged Saroa arm by default."""
    if path is None:
        text = resources.files("planning").joinpath("data/saroa.toml").read_text()
    else:
        text = Path(path).read_text()
    return RobotDescription.model_validate(tomllib.loads(text))
