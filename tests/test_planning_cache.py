"""Bounded memory in the planning process (issue 9, finding 6): the roadmap cache is an LRU
of a documented size, and seeds are limited to a documented range at every door."""

from __future__ import annotations

import numpy as np
import pytest

from planning.robot import load_robot
from service.api import SEED_MAX
from service.plan_worker import PlanJob
from service.planning_job import (
    ROADMAP_CACHE_SIZE,
    BadInput,
    PlanningContext,
    check_seed,
)


@pytest.fixture(scope="module")
def ctx() -> PlanningContext:
    return PlanningContext.open("bladder")


def test_the_cache_keeps_the_most_recently_used_planners(ctx: PlanningContext) -> None:
    ctx.planners.clear()
    ctx.cache_size, built = 2, ctx.builds
    p1 = ctx.planner("joint", 1)
    ctx.planner("joint", 2)
    assert ctx.planner("joint", 1) is p1  # a hit: no build, and seed 1 is now the newest
    ctx.planner("joint", 3)  # evicts seed 2, the least recently used
    assert list(ctx.planners) == [("joint", 1), ("joint", 3)]
    assert ctx.builds - built == 3
    ctx.planner("joint", 2)  # built again
    assert list(ctx.planners) == [("joint", 3), ("joint", 2)] and ctx.builds - built == 4
    assert len(ctx.planners) == ctx.cache_size


def test_many_seeds_never_grow_the_cache_past_its_size(ctx: PlanningContext) -> None:
    ctx.planners.clear()
    ctx.cache_size = 3
    for seed in range(10, 15):
        ctx.planner("position" if seed % 2 else "joint", seed)
        assert len(ctx.planners) <= 3
    assert len(ctx.planners) == 3


def test_a_context_uses_the_documented_cache_size() -> None:
    assert PlanningContext.open("bladder").cache_size == ROADMAP_CACHE_SIZE == 8


@pytest.mark.parametrize("seed", [-1, SEED_MAX + 1, 2**31 - 1, True])
def test_seeds_outside_the_range_are_refused_before_any_build(
    ctx: PlanningContext, seed: int
) -> None:
    built = ctx.builds
    with pytest.raises(BadInput, match=rf"seed {seed!r} outside \[0, {SEED_MAX}\]"):
        ctx.planner("joint", seed)
    assert ctx.builds == built
    with pytest.raises(BadInput, match="outside"):
        check_seed(seed)


def test_a_plan_job_with_a_seed_outside_the_range_is_refused() -> None:
    robot = load_robot()

    def job(seed: int) -> PlanJob:
        return PlanJob(
            scene="bladder",
            scene_path=None,
            robot=robot,
            planner="joint",
            seed=seed,
            q_start_rad=np.zeros(3),
            q_goal_rad=np.zeros(3),
            control_period_s=0.004,
            velocity_scaling=1.0,
            acceleration_scaling=1.0,
            tip_speed_max_mm_s=20.0,
        )

    assert job(SEED_MAX).seed == SEED_MAX
    with pytest.raises(BadInput, match="outside"):
        job(2**31 - 1)
