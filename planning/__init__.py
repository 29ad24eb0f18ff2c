"""Planning side of the framework: the ego of a scene, its planning cost, and planners that drive it
on predictions (open and closed loop, `planning.rollout`; docs/planners.md).

It consumes scenes and predictions and never imports `trainers/` (docs/design.md).
"""
