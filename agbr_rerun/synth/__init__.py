"""Synthetic legged robots that write real-format mocap recordings with a known ground truth.

`simulate_bigant` / `simulate_multipod` return a `Simulation` (noisy `trial`, `truth`, `robot`);
`robot.body_velocity(shape, shape_vel, friction=None)` is the true motility map the simulator used.
"""
from __future__ import annotations

from .bigant import BigAnt, simulate_bigant
from .multipod import Multipod, simulate_multipod
from .truth import GroundTruth, Simulation

ROBOTS = {"bigant": BigAnt, "multipod": Multipod}

__all__ = ["BigAnt", "Multipod", "GroundTruth", "Simulation", "simulate_bigant", "simulate_multipod",
           "robot_from_truth", "ROBOTS"]


def robot_from_truth(truth: GroundTruth):
    """Rebuild the robot (the true motility map) a `GroundTruth` was simulated with."""
    return ROBOTS[truth.meta["robot"]](**truth.meta["robot_params"])
