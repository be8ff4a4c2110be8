"""What every synthetic robot shares: the true motility map and the simulate-to-mocap pipeline."""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any

import numpy as np

from ..config import is_body_marker
from ..trial import Trial
from .mocap import add_gaps, rigid_body_poses, to_world
from .physics import contact_weight, integrate_se2, solve_body_velocity
from .truth import GroundTruth, Simulation


class PlanarRobot:
    """A rigid body frame on F feet whose body-frame positions are functions of an n-dim shape.

    Subclasses set `name`, `foot_names`, `shape_names`, `body_height`, `mu` (F,) and implement
    `foot_kinematics(shape) -> (local (N, F, 3) m in the body frame, jac (N, F, 2, n) d(x, y)/d shape)`
    and `marker_layout(shape) -> (names, local (N, M, 3))`.
    """

    name = "robot"
    foot_names: list[str] = []
    shape_names: list[str] = []

    def __init__(
        self,
        *,
        eps: float,
        mu: float,
        contact_height: float,
        contact_width: float,
        contact_floor: float,
        body_height: float,
    ) -> None:
        self.eps = eps
        self.mu = mu
        self.contact_height = contact_height
        self.contact_width = contact_width
        self.contact_floor = contact_floor
        self.body_height = body_height

    def get_params(self) -> dict[str, Any]:
        """Constructor parameters (JSON scalars), enough to rebuild the robot."""
        names = [p for p in inspect.signature(type(self).__init__).parameters if p != "self"]
        return {n: getattr(self, n) for n in names}

    def contact(self, shape: np.ndarray) -> np.ndarray:
        """(N, F) contact weights in [floor, 1] from the feet's heights above the ground."""
        local, _ = self.foot_kinematics(shape)
        return contact_weight(
            local[..., 2] + self.body_height, self.contact_height, self.contact_width, self.contact_floor
        )

    def body_velocity(
        self,
        shape: np.ndarray,
        shape_vel: np.ndarray,
        friction: np.ndarray | None = None,
        lateral: np.ndarray | None = None,
    ) -> np.ndarray:
        """The true motility map: body twist (N, 3) (v_x, v_y m/s, ω rad/s) for shape (N, n), ṙ (N, n) rad/s.

        `friction`: per-foot coefficients (F,) or (N, F); None uses the nominal `mu`.
        `lateral`: per-foot ratio of sideways to fore-aft friction (F,) or (N, F); None is isotropic (1).
        """
        p, pdot, c = self.balance_inputs(shape, shape_vel, friction)
        return solve_body_velocity(p, pdot, c, self.eps, lateral=lateral)

    def balance_inputs(self, shape: np.ndarray, shape_vel: np.ndarray, friction: np.ndarray | None = None):
        """(p (N, F, 2), ṗ (N, F, 2), c = μ·w (N, F)) of the balance problem at (shape, shape_vel)."""
        shape = np.atleast_2d(np.asarray(shape, dtype=np.float64))
        shape_vel = np.atleast_2d(np.asarray(shape_vel, dtype=np.float64))
        n = len(self.shape_names)
        if shape.shape != shape_vel.shape or shape.ndim != 2 or shape.shape[1] != n:
            raise ValueError(
                f"{self.name}: shape and shape_vel must both be (N, {n}), got {shape.shape} and {shape_vel.shape}"
            )
        local, jac = self.foot_kinematics(shape)
        pdot = np.einsum("nfaj,nj->nfa", jac, shape_vel)
        w = contact_weight(
            local[..., 2] + self.body_height, self.contact_height, self.contact_width, self.contact_floor
        )
        mu = np.broadcast_to(self.mu if friction is None else np.asarray(friction, dtype=np.float64), w.shape)
        return local[..., :2], pdot, mu * w

    def wrap_shape(self, shape: np.ndarray) -> np.ndarray:
        return shape


GaitFn = Callable[[np.ndarray], tuple[np.ndarray, ...]]


def simulate(
    robot: PlanarRobot,
    gait: GaitFn,
    *,
    seconds: float,
    rate: float,
    oversample: int,
    noise: float,
    gaps_per_minute: float,
    gap_mean_frames: float,
    gap_max_frames: int,
    rng_mocap: np.random.Generator,
    rng_gaps: np.random.Generator,
    pose0: tuple[float, float, float],
    conditions: dict[str, Any],
    body_layout: np.ndarray | None,
    meta: dict[str, Any],
) -> Simulation:
    """Run `gait` (t → shape, shape_vel, friction (·, F), phase Φ unwrapped[, lateral (·, F)]) through the
    robot to a trial; a gait that returns `lateral` (per-foot sideways/fore-aft friction ratio) gets it into
    the balance and into `truth.lateral`.

    The balance is solved and the pose integrated on a grid `oversample` times finer than `rate`; the
    truth and the markers are sampled at `rate`. `body_layout` (M_b, 3): when given, the `body_*` markers'
    body-frame layout, from which a Qualisys-style 6D body named "body" is fitted to the noisy markers.
    """
    n = int(round(seconds * rate))
    t_fine = np.arange((n - 1) * oversample + 1) / (rate * oversample)
    shape, shape_vel, friction, Phi, *extra = gait(t_fine)
    lateral = extra[0] if extra else None
    v = robot.body_velocity(shape, shape_vel, friction, lateral)
    pose = integrate_se2(v, 1.0 / (rate * oversample), pose0)[::oversample]
    sl = slice(None, None, oversample)
    shape, shape_vel, friction, Phi, v = shape[sl], shape_vel[sl], friction[sl], Phi[sl], v[sl]
    if lateral is not None:
        lateral = np.ascontiguousarray(lateral[sl])
    times = np.arange(n) / rate
    cycle = np.floor(Phi / (2 * np.pi))
    stride_starts = np.flatnonzero(np.diff(cycle) > 0) + 1
    truth = GroundTruth(
        times=times,
        pose=pose,
        v_body=v,
        phase=np.mod(Phi, 2 * np.pi),
        stride_starts=stride_starts.astype(np.int64),
        shape=robot.wrap_shape(shape),
        shape_vel=shape_vel,
        friction=np.ascontiguousarray(friction),
        contact=robot.contact(shape),
        meta=meta,
        lateral=lateral,
    )
    names, local = robot.marker_layout(shape)
    clean = to_world(pose, local, robot.body_height)
    markers = clean + noise * rng_mocap.standard_normal(clean.shape)
    feet = np.array([i for i, m in enumerate(names) if m.startswith("foot")])
    markers = add_gaps(
        markers,
        feet,
        rng_gaps,
        rate=rate,
        per_minute=gaps_per_minute,
        mean_frames=gap_mean_frames,
        max_frames=gap_max_frames,
    )
    bodies = {}
    if body_layout is not None:
        body_idx = [i for i, m in enumerate(names) if is_body_marker(m)]
        bodies["body"] = rigid_body_poses(markers[:, body_idx], body_layout)
    trial = Trial(
        times=times,
        markers=markers,
        marker_names=names,
        rate=rate,
        bodies=bodies,
        conditions=conditions,
        source={"path": None, "format": "synthetic", "header": {}},
    )
    return Simulation(trial=trial, truth=truth, robot=robot)
