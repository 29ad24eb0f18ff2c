"""AdvDO attack library: dynamics, bounds, reconstruction, losses, attacks, realism metrics."""

from advdo.attacks import (
    AdvDO,
    AttackResult,
    NoAttack,
    Search,
    attack_mode,
    consecutive_windows,
    select_adversary,
)
from advdo.bounds import DatasetBounds, PhysicalBounds, physical_violated, track_kinematics
from advdo.dynamics import inverse, rollout, rollout_backward
from advdo.realism import curve_similarity, history_deviation, violation_rate
from advdo.reconstruct import Reconstruction, reconstruct

__all__ = [
    "AdvDO",
    "AttackResult",
    "DatasetBounds",
    "NoAttack",
    "PhysicalBounds",
    "Reconstruction",
    "Search",
    "attack_mode",
    "consecutive_windows",
    "curve_similarity",
    "history_deviation",
    "inverse",
    "physical_violated",
    "reconstruct",
    "rollout",
    "rollout_backward",
    "select_adversary",
    "track_kinematics",
    "violation_rate",
]
