"""Gait clocks with stride-to-stride variability: a smooth global phase and smooth per-stride parameters."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline, PchipInterpolator


@dataclass
class StrideClock:
    """Global gait phase Φ(t) (rad, unwrapped) whose k-th cycle lasts `periods[k]` seconds.

    Φ passes 2πk at `knots[k]`; between knots it is a monotone C¹ (PCHIP) interpolant, so the stride
    frequency changes smoothly from stride to stride.
    """

    knots: np.ndarray  # (K+1,) s
    phase0: float  # Φ at knots[0], rad

    def __post_init__(self) -> None:
        cycles = self.phase0 + 2 * np.pi * np.arange(len(self.knots))
        self._interp = PchipInterpolator(self.knots, cycles)
        self._rate = self._interp.derivative()

    def phase(self, t: np.ndarray) -> np.ndarray:
        return self._interp(t)

    def phase_rate(self, t: np.ndarray) -> np.ndarray:
        return self._rate(t)

    @classmethod
    def random(cls, seconds: float, freq: float, jitter: float, rng: np.random.Generator) -> StrideClock:
        """Clock covering [0, seconds] with stride frequencies freq·(1 + jitter·N(0,1)) (clipped at ±2.5σ)."""
        n = int(np.ceil(seconds * freq * 1.6)) + 4
        periods = 1.0 / (freq * (1.0 + jitter * np.clip(rng.standard_normal(n), -2.5, 2.5)))
        start = -periods[0] * rng.uniform(0.0, 1.0)  # t = 0 falls inside the first stride
        return cls(knots=start + np.concatenate([[0.0], np.cumsum(periods)]), phase0=0.0)


def stride_parameters(
    nominal: np.ndarray, n_strides: int, rel_jitter: float, abs_jitter: float, rng: np.random.Generator
) -> np.ndarray:
    """(n_strides, n) per-stride values: nominal·(1 + rel·N) + abs·N, normal draws clipped at ±2.5σ."""
    nominal = np.asarray(nominal, dtype=np.float64)
    z1 = np.clip(rng.standard_normal((n_strides,) + nominal.shape), -2.5, 2.5)
    z2 = np.clip(rng.standard_normal((n_strides,) + nominal.shape), -2.5, 2.5)
    return nominal * (1.0 + rel_jitter * z1) + abs_jitter * z2


def smooth_in_phase(values: np.ndarray, phase: np.ndarray, phase0: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Interpolate per-stride values (K, n) given at Φ = phase0 + 2π(k − 1) + π (mid-stride;
    row 0 belongs to the stride before the clock starts) to Φ (T,).

    Returns (value (T, n), d value / dΦ (T, n)) of a C² cubic spline, so parameters never jump.
    """
    k = np.arange(values.shape[0])
    spline = CubicSpline(phase0 + 2 * np.pi * (k - 1) + np.pi, values, axis=0, bc_type="natural")
    return spline(phase), spline(phase, 1)
