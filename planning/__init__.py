"""Pure planning core: robot model, kinematics with the pivot constraint, scenes, joint-space obstacle mapping, planners, timing and path metrics."""
