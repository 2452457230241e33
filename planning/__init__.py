"""Pure planning core: robot model, pivot kinematics, scenes, joint-space obstacle mapping,
planners, timing and path metrics."""
