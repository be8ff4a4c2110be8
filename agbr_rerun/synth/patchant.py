"""BigANT-like hexapod on patchy ground: a hidden ground state that makes its motility map multi-valued.

The robot, gait and markers are the BigANT-like ones (`bigant.py`). The ground along its path alternates
between two kinds, each patch several strides long:

- patch A, a hard floor: isotropic friction (the shipped BigANT's ground);
- patch B, soft ground in which each foot's sagittal cleat digs in: sliding sideways (body y) meets
  `lateral_b` times the friction of sliding fore-aft.

Steering works by sideways slip of the stance feet (left and right cranks sweep differently), so the
same shape motion (r, ṙ) turns the robot about 6 times less on patch B: v_b is not a function of
(r, ṙ) alone. The mocap does not see the ground; the previous output v_b does (the locomotion form of
the two branches of y² = (x − 1)²(x + 1)²).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .base import simulate
from .bigant import _TRIPOD_OFFSET, BigAnt, check_bigant_args, tripod_gait
from .truth import Simulation

#: crank angle past mid-stance (rad) from which a foot's ground may change: the foot is ≥ 10 mm up
#: (contact weight ≤ 1e-3) until 2π minus this angle, where it lands on its next step's ground
LIFTED_FROM = 1.4


class PatchAnt(BigAnt):
    """The BigANT-like hexapod; its true map takes each foot's ground as an input.

    `body_velocity(shape, shape_vel, friction, lateral)`: `lateral` (N, 6) is the per-foot ratio of
    sideways to fore-aft friction (1 on patch A, `lateral_b` on patch B); None is patch A everywhere.
    """

    name = "patchant"


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


@dataclass
class PatchLayout:
    """Ground along the path: patches alternating A/B between `edges` (m along the path, increasing).

    `first` is the kind (0 = A, 1 = B) before edges[0]; the kind flips at every edge, over a smooth
    (C¹ smoothstep) transition `edge_width` m wide, exactly 0 or 1 elsewhere.
    """

    edges: np.ndarray
    first: int
    edge_width: float

    def b_share(self, s: np.ndarray) -> np.ndarray:
        """Share (same shape as s) of patch-B ground at along-path positions s (m): 0 on A, 1 on B."""
        s = np.asarray(s, dtype=np.float64)
        e = self.edges
        n = np.searchsorted(e, s)  # e[n - 1] < s <= e[n]
        lo, hi = np.clip(n - 1, 0, len(e) - 1), np.clip(n, 0, len(e) - 1)
        m = np.where(np.abs(s - e[lo]) <= np.abs(s - e[hi]), lo, hi)  # the nearest edge
        before = (self.first + m) % 2
        after = 1 - before
        return before + (after - before) * _smoothstep((s - e[m]) / self.edge_width + 0.5)

    @classmethod
    def random(
        cls, extent: float, lengths: tuple[float, float], edge_width: float, rng: np.random.Generator
    ) -> PatchLayout:
        """Patches of lengths uniform in `lengths` (m) covering [0, extent]; 0 falls inside the first one."""
        lo, hi = lengths
        n = int(np.ceil(extent / lo)) + 2
        sizes = rng.uniform(lo, hi, n)
        first_edge = rng.uniform(0.0, sizes[0])
        return cls(
            edges=first_edge + np.concatenate([[0.0], np.cumsum(sizes[1:])]),
            first=int(rng.integers(2)),
            edge_width=edge_width,
        )

    def to_json(self) -> dict:
        return {"edges": [float(x) for x in self.edges], "first": self.first, "edge_width": self.edge_width}


def patch_label(b: np.ndarray, contact: np.ndarray) -> np.ndarray:
    """(T,) contact-weighted share of the load on patch B from per-foot shares b (T, F) and weights (T, F)."""
    return np.sum(b * contact, axis=1) / np.sum(contact, axis=1)


def simulate_patchant(
    steer: float = 0.5,
    seconds: float = 33.0,
    seed: int = 0,
    *,
    rate: float = 120.0,
    stride_freq: float = 1.0,
    half_sweep: float = 0.6,
    steer_gain: float = 0.6,
    freq_jitter: float = 0.10,
    sweep_jitter: float = 0.15,
    phase_jitter: float = 0.15,
    friction_jitter: float = 0.05,
    lateral_a: float = 1.0,
    lateral_b: float = 2.0,
    patch_lengths: tuple[float, float] = (1.5, 3.0),
    edge_width: float = 0.05,
    stride_length: float = 0.24,
    noise: float = 0.3e-3,
    gaps_per_minute: float = 2.0,
    gap_mean_frames: float = 8.0,
    gap_max_frames: int = 40,
    oversample: int = 4,
    **robot_params,
) -> Simulation:
    """Simulate the BigANT-like hexapod walking over alternating ground patches A and B.

    Gait, steering, jitter and mocap are those of `simulate_bigant` (same seed → same gait and markers
    noise; on patch A everywhere the two give the same trial). The ground is laid along the path in
    gait units: foot i's m-th step lands at s = `stride_length`·(m − o_i/2π) + x_hip,i (o_i its tripod's
    phase offset), keeps that ground through the stance and changes to the next step's ground only in
    mid-swing (crank angle beyond `LIFTED_FROM` from mid-stance), so the front feet cross an edge first
    and no stance foot ever changes its ground. Its sideways/fore-aft
    friction ratio is `lateral_a` on A and `lateral_b` on B; patch lengths are uniform in `patch_lengths`
    (m, about 6–12 strides); the kind of the first patch and the offset of its edge are random.
    Ground truth adds `lateral` (T, 6) and `patch` (T,) (see `GroundTruth`); `meta["ground"]` holds
    the layout. Units: s, Hz, rad, m.
    """
    check_bigant_args(steer, seconds, rate, stride_freq)
    lo, hi = patch_lengths
    if not (0.0 < lo <= hi and edge_width > 0.0 and stride_length > 0.0 and lateral_a > 0 and lateral_b > 0):
        raise ValueError(
            f"patch_lengths {patch_lengths} must satisfy 0 < lo <= hi; edge_width {edge_width}, "
            f"stride_length {stride_length}, lateral_a {lateral_a}, lateral_b {lateral_b} must be > 0"
        )
    robot = PatchAnt(**robot_params)
    # The first four streams are simulate_bigant's, so a seed draws the same gait and noise; the fifth lays the ground.
    seeds = np.random.SeedSequence(seed).spawn(5)
    rng_gait, rng_mocap, rng_gaps, rng_pose, rng_ground = (np.random.default_rng(s) for s in seeds)
    gait_params = {
        "stride_freq": stride_freq,
        "half_sweep": half_sweep,
        "steer_gain": steer_gain,
        "freq_jitter": freq_jitter,
        "sweep_jitter": sweep_jitter,
        "phase_jitter": phase_jitter,
        "friction_jitter": friction_jitter,
    }
    base_gait = tripod_gait(steer, seconds, rng_gait, mu=robot.mu, **gait_params)
    # the path covers < 2 strides per nominal period plus the body's reach
    layout = PatchLayout.random(
        stride_length * (2.0 * seconds * stride_freq + 2.0) + 1.0, (lo, hi), edge_width, rng_ground
    )
    hips = np.tile([robot.hip_x, 0.0, -robot.hip_x], 2)
    share = {}

    def step_ground(step: np.ndarray) -> np.ndarray:
        """Patch-B share under each foot (·, 6) on its `step`-th stance: where it lands, at the nominal
        phase of that mid-stance (crank at 2π·step), `stride_length` m of path per stride."""
        return layout.b_share(stride_length * (step - _TRIPOD_OFFSET / (2.0 * np.pi)) + hips)

    def gait(t):
        q, qdot, mu, Phi = base_gait(t)
        # each foot keeps its stance's ground; it changes to the next step's only while the foot is lifted
        z = q - LIFTED_FROM
        step = np.floor(z / (2.0 * np.pi))
        swing = _smoothstep((z - 2.0 * np.pi * step) / (2.0 * np.pi - 2.0 * LIFTED_FROM))
        now, nxt = step_ground(step), step_ground(step + 1.0)
        b = now + (nxt - now) * swing
        share["b"] = b
        return q, qdot, mu, Phi, lateral_a + (lateral_b - lateral_a) * b

    pose0 = (rng_pose.uniform(-0.5, 0.5), rng_pose.uniform(-0.5, 0.5), rng_pose.uniform(-np.pi, np.pi))
    conditions = {"robot": "patchant", "steer": float(steer), "seed": int(seed)}
    if stride_freq != 1.0:
        conditions["stride_freq"] = float(stride_freq)
    ground = {
        "lateral_a": lateral_a,
        "lateral_b": lateral_b,
        "patch_lengths": [lo, hi],
        "stride_length": stride_length,
        **layout.to_json(),
    }
    meta = {
        "robot": "patchant",
        "robot_params": robot.get_params(),
        "steer": float(steer),
        "seed": int(seed),
        "gait": gait_params,
        "ground": ground,
        "mocap": {"rate": rate, "noise": noise, "gaps_per_minute": gaps_per_minute},
    }
    sim = simulate(
        robot,
        gait,
        seconds=seconds,
        rate=rate,
        oversample=oversample,
        noise=noise,
        gaps_per_minute=gaps_per_minute,
        gap_mean_frames=gap_mean_frames,
        gap_max_frames=gap_max_frames,
        rng_mocap=rng_mocap,
        rng_gaps=rng_gaps,
        pose0=pose0,
        conditions=conditions,
        body_layout=robot.body_markers()[1],
        meta=meta,
    )
    sim.truth.patch = patch_label(share["b"][::oversample], sim.truth.contact)
    return sim
