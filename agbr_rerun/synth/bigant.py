"""BigANT-like hexapod: six 1-DoF cranks, tripod gait on a Buehler-style clock, steering by sweep asymmetry."""

from __future__ import annotations

import numpy as np

from .base import PlanarRobot, simulate
from .gait import StrideClock, smooth_in_phase, stride_parameters
from .truth import Simulation

LEGS = ["L1", "L2", "L3", "R1", "R2", "R3"]  # 1 = front; L = left (+y)
_SIDE = np.array([1.0, 1.0, 1.0, -1.0, -1.0, -1.0])
_TRIPOD_OFFSET = np.array([0.0, np.pi, 0.0, np.pi, 0.0, np.pi])  # {L1, R2, L3} and {R1, L2, R3}


class BigAnt(PlanarRobot):
    """Hexapod body (0.5 m × 0.3 m) whose crank angle q_i moves foot i around a closed loop.

    Foot i in the body frame: x = hip_x_i − crank_length·sin q, y = ±foot_y, height above ground
    lift·((1 − cos q)/2)²: flat near q = 0 (stance), highest at q = π. Shape = the six crank angles.
    """

    name = "bigant"
    foot_names = [f"foot_{leg}" for leg in LEGS]
    shape_names = [f"crank_{leg}" for leg in LEGS]

    def __init__(
        self,
        *,
        hip_x: float = 0.2,
        foot_y: float = 0.2,
        crank_length: float = 0.1,
        lift: float = 0.06,
        body_length: float = 0.5,
        body_width: float = 0.3,
        body_height: float = 0.08,
        mu: float = 0.6,
        eps: float = 0.0005,
        contact_height: float = 0.003,
        contact_width: float = 0.001,
        contact_floor: float = 1e-4,
    ) -> None:
        super().__init__(
            eps=eps,
            mu=mu,
            contact_height=contact_height,
            contact_width=contact_width,
            contact_floor=contact_floor,
            body_height=body_height,
        )
        self.hip_x = hip_x
        self.foot_y = foot_y
        self.crank_length = crank_length
        self.lift = lift
        self.body_length = body_length
        self.body_width = body_width

    def foot_kinematics(self, shape: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q = np.asarray(shape, dtype=np.float64)
        hips = np.tile([self.hip_x, 0.0, -self.hip_x], 2)
        local = np.empty(q.shape + (3,))
        local[..., 0] = hips - self.crank_length * np.sin(q)
        local[..., 1] = _SIDE * self.foot_y
        local[..., 2] = self.lift * ((1.0 - np.cos(q)) / 2.0) ** 2 - self.body_height
        jac = np.zeros(q.shape + (2, q.shape[-1]))
        idx = np.arange(q.shape[-1])
        jac[..., idx, 0, idx] = -self.crank_length * np.cos(q)
        return local, jac

    def body_markers(self) -> tuple[list[str], np.ndarray]:
        """Four rigid body markers (an asymmetric layout, as a Qualisys rigid body needs), body frame, m."""
        hl, hw = 0.45 * self.body_length, 0.4 * self.body_width
        layout = np.array([[hl, hw, 0.03], [hl, -hw, 0.03], [-hl, hw, 0.03], [-0.7 * hl, -hw, 0.06]])
        return ["body_front_left", "body_front_right", "body_rear_left", "body_rear_right"], layout

    def marker_layout(self, shape: np.ndarray) -> tuple[list[str], np.ndarray]:
        names, layout = self.body_markers()
        feet, _ = self.foot_kinematics(shape)
        body = np.broadcast_to(layout, feet.shape[:-2] + layout.shape)
        return names + self.foot_names, np.concatenate([body, feet], axis=-2)

    def wrap_shape(self, shape: np.ndarray) -> np.ndarray:
        return np.mod(shape + np.pi, 2 * np.pi) - np.pi


def buehler_clock(psi: np.ndarray, half_sweep: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Smooth Buehler clock q = 2·atan(ρ tan(ψ/2)), ρ = tan(a/2), continued over every cycle.

    The crank sweeps [−a, a] (stance) in the half cycle |ψ| ≤ π/2 and the rest of the circle in the other
    half. Returns (q, ∂q/∂ψ, ∂q/∂a) for clock angle ψ (rad, unwrapped) and half-sweep a (rad).
    """
    rho = np.tan(half_sweep / 2.0)
    c, s = np.cos(psi / 2.0), np.sin(psi / 2.0)
    den = c * c + rho * rho * s * s
    q = psi + 2.0 * np.arctan((rho - 1.0) * s * c / (c * c + rho * s * s))
    dq_dpsi = rho / den
    dq_drho = np.sin(psi) / den
    return q, dq_dpsi, dq_drho * 0.5 / np.cos(half_sweep / 2.0) ** 2


def tripod_gait(
    steer: float,
    seconds: float,
    rng: np.random.Generator,
    *,
    mu: float,
    stride_freq: float,
    half_sweep: float,
    steer_gain: float,
    freq_jitter: float,
    sweep_jitter: float,
    phase_jitter: float,
    friction_jitter: float,
):
    """The jittered tripod gait: t → (crank angles q (T, 6), q̇ (T, 6), per-foot μ (T, 6), phase Φ (T,)).

    Draws, in this order from `rng`, the stride clock, per-stride half-sweeps, clock phases and frictions.
    """
    clock = StrideClock.random(seconds, stride_freq, freq_jitter, rng)
    k = len(clock.knots) + 1
    nominal = half_sweep * (1.0 - steer_gain * steer * _SIDE)
    sweeps = np.clip(stride_parameters(nominal, k, sweep_jitter, 0.0, rng), 0.05, 2.5)
    phases = stride_parameters(np.zeros(6), k, 0.0, phase_jitter, rng)
    frictions = stride_parameters(np.full(6, mu), k, friction_jitter, 0.0, rng)

    def gait(t):
        Phi, dPhi = clock.phase(t), clock.phase_rate(t)
        a, da = smooth_in_phase(sweeps, Phi)
        d, dd = smooth_in_phase(phases, Phi)
        mu_t, _ = smooth_in_phase(frictions, Phi)
        psi = Phi[:, None] + _TRIPOD_OFFSET + d
        q, dq_dpsi, dq_da = buehler_clock(psi, a)
        qdot = dPhi[:, None] * (dq_dpsi * (1.0 + dd) + dq_da * da)
        return q, qdot, mu_t, Phi

    return gait


def check_bigant_args(steer: float, seconds: float, rate: float, stride_freq: float) -> None:
    if not 0.0 <= steer <= 1.0:
        raise ValueError(f"steer must be in [0, 1], got {steer}")
    if not seconds * rate >= 2:
        raise ValueError(f"a trial needs at least two frames, got {seconds} s at {rate} Hz")
    if not 0.0 < stride_freq <= 10.0:
        raise ValueError(f"stride_freq must be in (0, 10] Hz, got {stride_freq}")


def simulate_bigant(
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
    noise: float = 0.3e-3,
    gaps_per_minute: float = 2.0,
    gap_mean_frames: float = 8.0,
    gap_max_frames: int = 40,
    oversample: int = 4,
    **robot_params,
) -> Simulation:
    """Simulate a BigANT-like trial: steering s ∈ [0, 1] scales the left/right half-sweeps by (1 ∓ gain·s).

    Per stride and leg the half-sweep is jittered by `sweep_jitter` (relative) and the clock phase by
    `phase_jitter` rad, the stride frequency by `freq_jitter`; the hidden part is the per-stride, per-foot
    friction jitter. `stride_freq` (Hz) sets the speed: the gait is the same function of phase at every
    frequency, so with `seconds · stride_freq` held fixed a seed draws the same strides, only faster or
    slower. Markers: `noise` m Gaussian, foot occlusions as NaN. Units: s, Hz, rad, m.
    """
    check_bigant_args(steer, seconds, rate, stride_freq)
    robot = BigAnt(**robot_params)
    seeds = np.random.SeedSequence(seed).spawn(4)
    rng_gait, rng_mocap, rng_gaps, rng_pose = (np.random.default_rng(s) for s in seeds)
    gait_params = {
        "stride_freq": stride_freq,
        "half_sweep": half_sweep,
        "steer_gain": steer_gain,
        "freq_jitter": freq_jitter,
        "sweep_jitter": sweep_jitter,
        "phase_jitter": phase_jitter,
        "friction_jitter": friction_jitter,
    }
    gait = tripod_gait(steer, seconds, rng_gait, mu=robot.mu, **gait_params)
    pose0 = (rng_pose.uniform(-0.5, 0.5), rng_pose.uniform(-0.5, 0.5), rng_pose.uniform(-np.pi, np.pi))
    conditions = {"robot": "bigant", "steer": float(steer), "seed": int(seed)}
    if stride_freq != 1.0:
        conditions["stride_freq"] = float(stride_freq)
    meta = {
        "robot": "bigant",
        "robot_params": robot.get_params(),
        "steer": float(steer),
        "seed": int(seed),
        "gait": gait_params,
        "mocap": {"rate": rate, "noise": noise, "gaps_per_minute": gaps_per_minute},
    }
    return simulate(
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
