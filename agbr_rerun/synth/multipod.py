"""Multipod-like robot: three segments with a leg pair each, yaw (bending) and roll (leg lifting) waves."""

from __future__ import annotations

import numpy as np

from .base import PlanarRobot, simulate
from .gait import StrideClock, smooth_in_phase, stride_parameters
from .truth import Simulation

_J = np.array([[0.0, -1.0], [1.0, 0.0]])  # d/dα R(α) v = J R(α) v
# middle-segment marker tree, body frame (m): wide enough that 0.3 mm noise costs < 3 mrad of heading
_BODY_LAYOUT = np.array([[0.06, 0.08, 0.02], [0.06, -0.08, 0.02], [-0.06, 0.08, 0.04]])


class Multipod(PlanarRobot):
    """Segment chain front (0), middle (1, the body frame), rear (2), `spacing` m apart.

    Shape r = (yaw_0, yaw_1, roll_0, roll_1, roll_2) rad: yaw_0 turns segment 0 about the joint at
    x = +spacing/2, yaw_1 segment 2 about x = −spacing/2 (both relative to the middle segment).
    Roll β_j tilts segment j's leg pair: the left foot lifts to half_span·soft(sin β) (right: soft(−sin β)),
    soft(x) = (x + √(x² + δ²))/2 a smooth ramp. Markers sit on the segments' tops (they yaw, not roll).
    """

    name = "multipod"
    foot_names = [f"foot_{side}{j}" for j in range(3) for side in "LR"]
    shape_names = ["yaw_0", "yaw_1", "roll_0", "roll_1", "roll_2"]

    def __init__(
        self,
        *,
        spacing: float = 0.16,
        half_span: float = 0.12,
        lift_smoothing: float = 0.02,
        body_height: float = 0.06,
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
        self.spacing = spacing
        self.half_span = half_span
        self.lift_smoothing = lift_smoothing

    def _segments(self, shape: np.ndarray):
        """Per segment: (rotation (N, 2, 2), joint (2,), centre (N, 2)) in the body frame."""
        h = self.spacing / 2.0
        out = []
        for yaw, joint, arm in [(shape[:, 0], h, h), (None, 0.0, 0.0), (shape[:, 1], -h, -h)]:
            if yaw is None:
                R = np.broadcast_to(np.eye(2), (shape.shape[0], 2, 2))
            else:
                c, s = np.cos(yaw), np.sin(yaw)
                R = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
            centre = np.array([joint, 0.0]) + R @ np.array([arm, 0.0])
            out.append((R, np.array([joint, 0.0]), centre))
        return out

    def foot_kinematics(self, shape: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        shape = np.atleast_2d(np.asarray(shape, dtype=np.float64))
        N = shape.shape[0]
        local = np.empty((N, 6, 3))
        jac = np.zeros((N, 6, 2, 5))
        for j, (R, joint, centre) in enumerate(self._segments(shape)):
            sb = np.sin(shape[:, 2 + j])
            for k, side in enumerate((1.0, -1.0)):
                f = 2 * j + k
                xy = centre + R @ np.array([0.0, side * self.half_span])
                local[:, f, :2] = xy
                x = side * sb
                local[:, f, 2] = self.half_span * 0.5 * (x + np.sqrt(x * x + self.lift_smoothing**2)) - self.body_height
                if j != 1:  # outer segments swing about their joint
                    jac[:, f, :, 0 if j == 0 else 1] = (xy - joint) @ _J.T
        return local, jac

    def marker_layout(self, shape: np.ndarray) -> tuple[list[str], np.ndarray]:
        feet, _ = self.foot_kinematics(shape)
        N = feet.shape[0]
        w = 0.06
        segs = self._segments(np.atleast_2d(shape))
        names, pts = [], []
        body = _BODY_LAYOUT
        for name, p in zip(["body_a", "body_b", "body_c"], body):
            names.append(name)
            pts.append(np.broadcast_to(p, (N, 3)))
        for j in (0, 2):
            R, _, centre = segs[j]
            for name, off in ((f"seg{j}_a", [0.03, w / 2, 0.02]), (f"seg{j}_b", [-0.03, -w / 2, 0.03])):
                p = np.empty((N, 3))
                p[:, :2] = centre + R @ np.array(off[:2])
                p[:, 2] = off[2]
                names.append(name)
                pts.append(p)
        names += self.foot_names
        return names, np.concatenate([np.stack(pts, axis=1), feet], axis=1)

    def body_markers(self) -> tuple[list[str], np.ndarray]:
        return ["body_a", "body_b", "body_c"], _BODY_LAYOUT


def simulate_multipod(
    phase_offset: float = 1.1 * np.pi,
    seconds: float = 24.0,
    seed: int = 0,
    *,
    rate: float = 120.0,
    stride_freq: float = 1.0,
    yaw_amplitude: float = 0.35,
    roll_amplitude: float = 0.25,
    yaw_roll_lag: float = -np.pi / 2,
    rear_yaw_ratio: float = 1.0,
    freq_jitter: float = 0.10,
    amplitude_jitter: float = 0.15,
    phase_jitter: float = 0.15,
    friction_jitter: float = 0.002,
    noise: float = 0.3e-3,
    gaps_per_minute: float = 2.0,
    gap_mean_frames: float = 8.0,
    gap_max_frames: int = 40,
    oversample: int = 4,
    **robot_params,
) -> Simulation:
    """Simulate a Multipod-like trial with traveling waves of phase offset Δφ = `phase_offset` rad.

    roll_j = B sin(Φ − jΔφ), yaw_j = A sin(Φ − (j + ½)Δφ + lag) (joint j between segments j and j+1);
    per stride each coordinate's amplitude (relative) and phase (rad) are jittered, and the stride
    frequency; the hidden part is the per-foot friction jitter.
    """
    if not 0.0 < phase_offset < 2 * np.pi:
        raise ValueError(f"phase_offset must be in (0, 2π) rad, got {phase_offset}")
    if not seconds * rate >= 2:
        raise ValueError(f"a trial needs at least two frames, got {seconds} s at {rate} Hz")
    if not 0.0 < stride_freq <= 10.0:
        raise ValueError(f"stride_freq must be in (0, 10] Hz, got {stride_freq}")
    robot = Multipod(**robot_params)
    seeds = np.random.SeedSequence(seed).spawn(4)
    rng_gait, rng_mocap, rng_gaps, rng_pose = (np.random.default_rng(s) for s in seeds)
    clock = StrideClock.random(seconds, stride_freq, freq_jitter, rng_gait)
    k = len(clock.knots) + 1
    amp0 = np.array([yaw_amplitude, rear_yaw_ratio * yaw_amplitude] + [roll_amplitude] * 3)
    offsets = np.array(
        [
            -0.5 * phase_offset + yaw_roll_lag,
            -1.5 * phase_offset + yaw_roll_lag,
            0.0,
            -phase_offset,
            -2.0 * phase_offset,
        ]
    )
    amps = stride_parameters(amp0, k, amplitude_jitter, 0.0, rng_gait)
    phases = stride_parameters(np.zeros(5), k, 0.0, phase_jitter, rng_gait)
    frictions = stride_parameters(np.full(6, robot.mu), k, friction_jitter, 0.0, rng_gait)

    def gait(t):
        Phi, dPhi = clock.phase(t), clock.phase_rate(t)
        a, da = smooth_in_phase(amps, Phi)
        d, dd = smooth_in_phase(phases, Phi)
        mu, _ = smooth_in_phase(frictions, Phi)
        arg = Phi[:, None] + offsets + d
        q = a * np.sin(arg)
        qdot = dPhi[:, None] * (da * np.sin(arg) + a * np.cos(arg) * (1.0 + dd))
        return q, qdot, mu, Phi

    pose0 = (rng_pose.uniform(-0.5, 0.5), rng_pose.uniform(-0.5, 0.5), rng_pose.uniform(-np.pi, np.pi))
    ratio = float(phase_offset / np.pi)
    conditions = {
        "robot": "multipod",
        "phase_offset": float(phase_offset),
        "phase_offset_pi": round(ratio, 6),
        "seed": int(seed),
    }
    if stride_freq != 1.0:
        conditions["stride_freq"] = float(stride_freq)
    meta = {
        "robot": "multipod",
        "robot_params": robot.get_params(),
        "phase_offset": float(phase_offset),
        "seed": int(seed),
        "gait": {
            "stride_freq": stride_freq,
            "yaw_amplitude": yaw_amplitude,
            "roll_amplitude": roll_amplitude,
            "yaw_roll_lag": yaw_roll_lag,
            "freq_jitter": freq_jitter,
            "amplitude_jitter": amplitude_jitter,
            "phase_jitter": phase_jitter,
            "friction_jitter": friction_jitter,
        },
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
        body_layout=None,
        meta=meta,
    )
