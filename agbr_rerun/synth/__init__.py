"""Synthetic legged robots that write real-format mocap recordings with a known ground truth.

`simulate_bigant` / `simulate_multipod` / `simulate_patchant` return a `Simulation` (noisy `trial`,
`truth`, `robot`); `robot.body_velocity(shape, shape_vel, friction=None, lateral=None)` is the true
motility map the simulator used. `synth.replicates` derives fresh trial seeds and simulates them in memory.
"""

from __future__ import annotations

from .bigant import BigAnt, simulate_bigant
from .multipod import Multipod, simulate_multipod
from .patchant import PatchAnt, simulate_patchant
from .truth import GroundTruth, Simulation

ROBOTS = {"bigant": BigAnt, "multipod": Multipod, "patchant": PatchAnt}

__all__ = [
    "BigAnt",
    "Multipod",
    "PatchAnt",
    "GroundTruth",
    "Simulation",
    "simulate_bigant",
    "simulate_multipod",
    "simulate_patchant",
    "robot_from_truth",
    "ROBOTS",
]


def robot_from_truth(truth: GroundTruth):
    """Rebuild the robot (the true motility map) a `GroundTruth` was simulated with.

    `robot.body_velocity(truth.shape, truth.shape_vel, truth.friction, truth.lateral)` reproduces v_body.
    """
    return ROBOTS[truth.meta["robot"]](**truth.meta["robot_params"])
