"""Phaser-style phase estimation (Revzen & Guckenheimer 2008) and strides from phase cycles.

z-score each shape signal → Hilbert protophase → Fourier-series correction so the phase advances
uniformly (the protophase density's Fourier coefficients, Kralemann et al. 2008) → align at a Poincaré
section (upward zero crossing of the first signal) → combine the corrected phasors weighted by their
principal-component variance → one more correction and alignment of the combined phase. Fitted on
training segments, applied to any segment.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import hilbert
from scipy.stats import circmean

from .errors import ModelError

TWO_PI = 2 * np.pi


def _density_coeffs(theta: np.ndarray, order: int) -> np.ndarray:
    """S_n = mean(e^{−inθ}), n = 1..order (complex, (order,))."""
    n = np.arange(1, order + 1)
    return np.exp(-1j * np.outer(theta, n)).mean(axis=0)


def _correct(theta: np.ndarray, coeffs: np.ndarray) -> np.ndarray:
    """φ = θ + 2 Re Σ_n S_n/(in) (e^{inθ} − 1): uniform in time when θ's density has coefficients S_n."""
    n = np.arange(1, len(coeffs) + 1)
    e = np.exp(1j * np.multiply.outer(theta, n))
    return theta + 2 * np.real(((e - 1) * (coeffs / (1j * n))).sum(axis=-1))


def _protophase(z: np.ndarray) -> np.ndarray:
    """Hilbert protophases (L, k) of z-scored signals z (L, k).

    The Hilbert transform assumes a periodic record; a segment's ends break that and bend the phase over
    the first and last cycle. Padding each end with the data one (estimated) period away makes the
    record locally periodic, which removes most of that edge error."""
    L = len(z)
    cycles = np.abs(np.unwrap(np.angle(hilbert(z[:, 0])))[[0, -1]] @ [-1, 1]) / TWO_PI
    P = int(round(L / cycles)) if cycles >= 1.5 else 0
    if P < 4:
        return np.angle(hilbert(z, axis=0))
    padded = np.concatenate([z[P - P // 2 : P], z, z[L - P : L - P + P // 2]])
    return np.angle(hilbert(padded, axis=0))[P // 2 : P // 2 + L]


def _crossings(z0: np.ndarray) -> np.ndarray:
    """Frames where the first signal crosses zero upwards (the Poincaré section)."""
    return np.flatnonzero((z0[:-1] < 0) & (z0[1:] >= 0)) + 1


class PhaseEstimator:
    """Phase φ ∈ [0, 2π) of a periodic gait from its (reduced) shape signals.

    n_signals: how many leading shape signals to use (None = all); order: Fourier correction order;
    min_center_cycles: a segment at least this many training periods long is centred on its own mean
    (robust to gaits whose orbit sits elsewhere), shorter ones on the training mean.
    """

    def __init__(self, n_signals: int | None = 4, order: int = 8, min_center_cycles: float = 2.0):
        self.n_signals = n_signals
        self.order = order
        self.min_center_cycles = min_center_cycles

    # -- fitting --------------------------------------------------------------------------------
    def fit(self, segments: list[np.ndarray], rate: float) -> PhaseEstimator:
        """segments: list of (L_i, d) finite shape arrays sampled at `rate` Hz."""
        segs = [np.asarray(s, float) for s in segments if len(s) > 0]
        if not segs or any(s.ndim != 2 or not np.isfinite(s).all() for s in segs):
            raise ModelError("phase fit needs a list of finite (L, d) shape segments")
        d = segs[0].shape[1]
        if any(s.shape[1] != d for s in segs):
            raise ModelError("all shape segments must have the same number of columns")
        allx = np.concatenate(segs)
        self.rate_ = float(rate)
        self.mean_ = allx.mean(axis=0)
        self.std_ = allx.std(axis=0) + 1e-12
        k = d if self.n_signals is None else min(d, self.n_signals)
        z = [self._z(s, self.mean_)[:, :k] for s in segs]
        theta = [_protophase(zi) for zi in z]
        # signals at a harmonic of the gait (e.g. twice per stride) would break the combination: keep those
        # whose cycle count matches the leading signal's
        cycles = sum(np.abs(np.unwrap(t, axis=0)[-1] - np.unwrap(t, axis=0)[0]) for t in theta) / TWO_PI
        keep = np.flatnonzero(np.abs(cycles / cycles[0] - 1) < 0.25)
        if cycles[0] < 2:
            raise ModelError(f"training data holds {cycles[0]:.1f} gait cycles; need at least 2 to fit a phase")
        self.signals_ = keep
        th_all = np.concatenate(theta)[:, keep]
        self.coeffs_ = np.stack([_density_coeffs(th_all[:, j], self.order) for j in range(len(keep))])
        phis = [self._corrected(t[:, keep]) for t in theta]
        cross = [_crossings(zi[:, 0]) for zi in z]
        at_sec = np.concatenate([p[c] for p, c in zip(phis, cross)])
        if len(at_sec) < 2:
            raise ModelError("the shape never crosses its Poincaré section; cannot align phases")
        self.offsets_ = circmean(at_sec, high=np.pi, low=-np.pi, axis=0)
        self.weights_ = self.std_[keep] ** 2 / np.sum(self.std_[keep] ** 2)  # principal-component variances
        psi = [self._combine(p) for p in phis]
        self.final_coeffs_ = _density_coeffs(np.concatenate(psi), self.order)
        fin = [_correct(p, self.final_coeffs_) for p in psi]
        self.final_offset_ = float(circmean(np.concatenate([f[c] for f, c in zip(fin, cross)]), high=np.pi, low=-np.pi))
        self.period_ = float(sum(len(s) for s in segs) / rate / cycles[0])  # s per cycle
        return self

    # -- applying -------------------------------------------------------------------------------
    def _z(self, s: np.ndarray, center: np.ndarray) -> np.ndarray:
        return (s - center) / self.std_

    def _corrected(self, theta: np.ndarray) -> np.ndarray:
        return np.stack([_correct(theta[:, j], self.coeffs_[j]) for j in range(theta.shape[1])], axis=1)

    def _combine(self, phis: np.ndarray) -> np.ndarray:
        return np.angle((self.weights_ * np.exp(1j * (phis - self.offsets_))).sum(axis=1))

    def transform_segment(self, shape: np.ndarray) -> np.ndarray:
        """Phase (L,) in [0, 2π) of one gap-free segment of shape (L, d)."""
        if not hasattr(self, "coeffs_"):
            raise ModelError("PhaseEstimator is not fitted")
        shape = np.asarray(shape, float)
        if shape.ndim != 2 or shape.shape[1] != len(self.mean_):
            raise ModelError(f"shape must be (L, {len(self.mean_)}), got {shape.shape}")
        if not np.isfinite(shape).all():
            raise ModelError("shape segment contains NaN; split segments at gaps first")
        long = len(shape) >= self.min_center_cycles * self.period_ * self.rate_
        z = self._z(shape, shape.mean(axis=0) if long else self.mean_)
        k = len(self.mean_) if self.n_signals is None else min(len(self.mean_), self.n_signals)
        theta = _protophase(z[:, :k])[:, self.signals_]
        psi = self._combine(self._corrected(theta))
        return np.mod(_correct(psi, self.final_coeffs_) - self.final_offset_, TWO_PI)

    def transform(self, shape: np.ndarray, segments: list[tuple[int, int]]) -> np.ndarray:
        """Phase (T,) of a trial's shape (T, d); NaN outside the given (start, stop) segments."""
        out = np.full(len(shape), np.nan)
        for s, e in segments:
            out[s:e] = self.transform_segment(shape[s:e])
        return out

    # -- persistence ----------------------------------------------------------------------------
    def get_state(self):
        arrays = {
            "mean": self.mean_,
            "std": self.std_,
            "signals": self.signals_,
            "coeffs": self.coeffs_,
            "offsets": self.offsets_,
            "weights": self.weights_,
            "final_coeffs": self.final_coeffs_,
        }
        meta = {
            "n_signals": self.n_signals,
            "order": self.order,
            "min_center_cycles": self.min_center_cycles,
            "rate": self.rate_,
            "final_offset": self.final_offset_,
            "period": self.period_,
        }
        return arrays, meta

    @classmethod
    def from_state(cls, arrays, meta) -> PhaseEstimator:
        self = cls(meta["n_signals"], meta["order"], meta["min_center_cycles"])
        self.mean_, self.std_, self.signals_ = arrays["mean"], arrays["std"], arrays["signals"].astype(int)
        self.coeffs_, self.offsets_, self.weights_ = arrays["coeffs"], arrays["offsets"], arrays["weights"]
        self.final_coeffs_ = arrays["final_coeffs"]
        self.rate_, self.final_offset_, self.period_ = meta["rate"], meta["final_offset"], meta["period"]
        return self


def stride_starts(phase: np.ndarray, segments: list[tuple[int, int]]) -> tuple[np.ndarray, np.ndarray]:
    """Stride boundaries from phase cycles: (starts (S+1,) frames, valid (S,) bool).

    A stride starts where the phase completes a cycle (unwrapped phase passes a multiple of 2π for the
    first time, so noise jitter at the section does not create extra strides). Boundaries from all
    segments are merged; a stride whose ends lie in different segments spans a gap and is invalid.
    """
    starts, seg_id = [], []
    for i, (s, e) in enumerate(segments):
        u = np.maximum.accumulate(np.unwrap(phase[s:e]))
        cyc = np.floor(u / TWO_PI)
        idx = np.flatnonzero(np.diff(cyc) > 0) + 1 + s
        starts.append(idx)
        seg_id.append(np.full(len(idx), i))
    starts = np.concatenate(starts) if starts else np.zeros(0, int)
    seg_id = np.concatenate(seg_id) if seg_id else np.zeros(0, int)
    return starts.astype(int), seg_id[:-1] == seg_id[1:]
